"""Settings of the OPC UA server (``opcua``) and the endpoint URL's parsing."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlsplit

from appliance.base.net import is_loopback
from appliance.base.settings import setting

SCHEME = "opc.tcp"
SECURE_KEYS = ("opcua.certificate_file", "opcua.private_key_file", "opcua.user", "opcua.password_file")


@dataclass(frozen=True)
class Endpoint:
    host: str
    port: int


def parse_endpoint(url: str) -> Endpoint:
    """``opc.tcp://HOST:PORT`` -> host and port; ValueError naming what is wrong."""
    try:
        parts = urlsplit(url)
        port = parts.port
    except ValueError as exc:
        raise ValueError(f"not an OPC UA endpoint ({exc}): {url!r}") from None
    if parts.scheme != SCHEME:
        raise ValueError(f"expected opc.tcp://HOST:PORT, got {url!r}")
    if not parts.hostname:
        raise ValueError(f"no host in {url!r}")
    if port is None or port == 0:
        raise ValueError(f"no port in {url!r} (4840 is OPC UA's registered port)")
    if parts.username is not None or parts.password is not None:
        raise ValueError("credentials go in opcua.user and opcua.password_file, not in the URL")
    if parts.path not in ("", "/") or parts.query or parts.fragment:
        raise ValueError(f"an endpoint has no path or query here, got {url!r}")
    return Endpoint(parts.hostname, port)


@dataclass(frozen=True)
class OpcUaSettings:
    endpoint: str = setting(
        "",
        doc="Where the read-only OPC UA server listens, opc.tcp://HOST:PORT; empty: no OPC UA server. Beyond "
        "loopback only with certificate_file, private_key_file, user and password_file",
    )
    certificate_file: Path | None = setting(
        None,
        doc="The server's application instance certificate (DER or PEM): with it the endpoint offers security "
        "policy Basic256Sha256, SignAndEncrypt, and nothing else; null: no security (loopback only)",
    )
    private_key_file: Path | None = setting(None, doc="The private key (PEM) of certificate_file")
    user: str = setting("", doc="The one user a client must log in as (user name token); empty: anonymous")
    password_file: Path | None = setting(None, doc="File whose first line is the password of user")
    last_targets: int = setting(
        10, doc="Targets under LastTargets, newest first (Target00): the SCADA's window on the belt", min=1, max=100
    )
    update_period_s: float = setting(
        0.5,
        doc="How often the address space takes the status, counters and new targets from the service",
        min=0.05,
        max=60.0,
    )

    @property
    def secure(self) -> bool:
        return self.certificate_file is not None

    def __post_init__(self) -> None:
        if (self.certificate_file is None) != (self.private_key_file is None):
            raise ValueError("certificate_file and private_key_file go together: set both or neither")
        if bool(self.user) != (self.password_file is not None):
            raise ValueError("user and password_file go together: set both or neither")
        if self.user and not self.secure:
            raise ValueError(
                "user: a user name token needs an encrypted channel: set certificate_file and private_key_file"
            )
        if not self.endpoint:
            return
        endpoint = parse_endpoint(self.endpoint)
        if not is_loopback(endpoint.host) and not (self.secure and self.user):
            raise ValueError(
                f"endpoint {self.endpoint!r} listens beyond loopback: it needs security policy Basic256Sha256 and "
                f"user authentication: set {', '.join(SECURE_KEYS)}"
            )
