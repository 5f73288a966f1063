"""The service's HTTP endpoint: ``/metrics``, ``/health`` and the live view, with authentication and TLS.

Served by ``appliance/service/http_pool.py``'s worker pool (a fixed number of workers, every connection
within its deadline, one beyond the pool answered 503 from the accept loop):

- ``GET /metrics``: Prometheus text format 0.0.4; ``GET /health``: the JSON health document (200 when
  healthy, 503 when degraded or hung);
- with the live view (``service.live_view.enabled``): ``GET /`` the page (plain HTML and a little
  JavaScript, nothing fetched from elsewhere: it works offline), which polls ``GET /live.json`` every
  second, and ``GET /live/ID/recognition.jpg`` / ``crop.jpg``, the pictures of target ID;
- anything else: 404.

Loopback by default. Beyond loopback the configuration demands authentication (``service.http.auth``,
checked when it loads), and then every path asks for it: a bearer token (``Authorization: Bearer TOKEN``,
or once ``/?token=TOKEN`` in the browser, which answers with a cookie and the page without the token in
its address), or HTTP basic authentication, only over TLS (``service.http.tls``).
"""

from __future__ import annotations

import base64
import binascii
import contextlib
import hmac
import json
import logging
import ssl
import threading
import urllib.parse
from collections.abc import Callable
from http.server import BaseHTTPRequestHandler
from pathlib import Path
from typing import Any

from appliance.base.errors import ConfigError
from appliance.base.net import is_loopback
from appliance.config import HttpSettings
from appliance.service.http_pool import HTTP_WORKERS, REQUEST_TIMEOUT_S, PoolServer
from appliance.service.live_page import PAGE
from appliance.service.live_view import LiveView

log = logging.getLogger("appliance.service.web")

METRICS_TYPE = "text/plain; version=0.0.4; charset=utf-8"
COOKIE = "gangue_token"
Response = tuple[int, str, bytes, dict[str, str]]


def read_secret(path: Path, key: str) -> str:
    """The first line of ``path`` (a token or password file); ConfigError naming ``key`` if unusable."""
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(str(path), key, f"cannot read: {getattr(exc, 'strerror', None) or exc}") from None
    secret = text.splitlines()[0].strip() if text.strip() else ""
    if not secret:
        raise ConfigError(str(path), key, "is empty: its first line must hold the secret")
    return secret


class Authenticator:
    """Who may ask: a bearer token (header, cookie, or ``?token=`` once) and/or basic authentication."""

    def __init__(self, token: str = "", user: str = "", password: str = "") -> None:
        self.token, self.user, self.password = token, user, password

    @classmethod
    def from_settings(cls, http: HttpSettings) -> Authenticator | None:
        auth = http.auth
        if not auth.configured:
            return None
        token = read_secret(auth.token_file, "service.http.auth.token_file") if auth.token_file else ""
        password = ""
        if auth.basic_password_file is not None:
            password = read_secret(auth.basic_password_file, "service.http.auth.basic_password_file")
        return cls(token, auth.basic_user, password)

    @staticmethod
    def _same(given: str, wanted: str) -> bool:
        return bool(wanted) and hmac.compare_digest(given.encode(), wanted.encode())

    def allows(self, headers: Any) -> bool:
        """Whether the request's Authorization header or cookie carries the token or the basic credentials."""
        scheme, _, value = str(headers.get("Authorization", "")).partition(" ")
        if scheme.lower() == "bearer" and self._same(value.strip(), self.token):
            return True
        if scheme.lower() == "basic" and self.user:
            try:
                user, _, password = base64.b64decode(value.strip(), validate=True).decode().partition(":")
            except (binascii.Error, UnicodeDecodeError):
                return False
            return self._same(user, self.user) and self._same(password, self.password)
        for part in str(headers.get("Cookie", "")).split(";"):
            name, _, cookie = part.strip().partition("=")
            if name == COOKIE and self._same(cookie, self.token):
                return True
        return False

    def challenge(self) -> str:
        return 'Basic realm="gangue", charset="UTF-8"' if self.user else 'Bearer realm="gangue"'


class _TlsPoolServer(PoolServer):
    """The pool server whose TLS handshake runs on the worker, within the connection's deadline."""

    def finish_request(self, request: Any, client_address: Any) -> None:
        if isinstance(request, ssl.SSLSocket):
            request.settimeout(self.timeout_s)
            request.do_handshake()
        super().finish_request(request, client_address)


class WebServer:
    """The endpoint: an accept thread and ``workers`` handler threads, each connection within ``timeout_s``.
    ``health()`` returns (healthy, document); ``live`` is None without the live view."""

    def __init__(
        self,
        http: HttpSettings,
        metrics: Callable[[], str],
        health: Callable[[], tuple[bool, dict[str, Any]]],
        live: LiveView | None = None,
        *,
        workers: int = HTTP_WORKERS,
        timeout_s: float = REQUEST_TIMEOUT_S,
    ) -> None:
        auth = Authenticator.from_settings(http)
        tls = None
        if http.tls.cert_file is not None and http.tls.key_file is not None:
            tls = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)
            try:
                tls.load_cert_chain(http.tls.cert_file, http.tls.key_file)
            except (OSError, ssl.SSLError) as exc:
                raise ConfigError(str(http.tls.cert_file), "service.http.tls", f"cannot load: {exc}") from None
        if not is_loopback(http.host) and auth is None:  # the configuration refuses this already
            raise ConfigError("", "service.http.host", f"{http.host!r} is beyond loopback without service.http.auth")
        routes = _Routes(metrics, health, live, auth, secure=tls is not None)

        class Handler(BaseHTTPRequestHandler):
            server_version = "gangue"
            timeout = timeout_s  # every read and write of the connection

            def do_GET(self) -> None:
                try:
                    code, ctype, body, headers = routes.answer(self.path, self.headers)
                except Exception as exc:  # never take the service down from here
                    log.exception("http endpoint %s failed", self.path)
                    code, ctype, body, headers = 500, "text/plain", f"internal error: {exc}\n".encode(), {}
                self.send_response(code)
                self.send_header("Content-Type", ctype)
                self.send_header("Content-Length", str(len(body)))
                for name, value in headers.items():
                    self.send_header(name, value)
                self.end_headers()
                self.wfile.write(body)

            def log_message(self, format: str, *args: Any) -> None:
                log.debug("http %s " + format, self.client_address[0], *args)

        self._server = _TlsPoolServer((http.host, http.port), Handler, workers, timeout_s)
        if tls is not None:
            self._server.socket = tls.wrap_socket(self._server.socket, server_side=True, do_handshake_on_connect=False)
        addr = self._server.server_address
        self.host, self.port = str(addr[0]), int(addr[1])
        self.scheme = "https" if tls is not None else "http"
        self.live = live
        self._thread = threading.Thread(target=self._server.serve_forever, name="gangue-http", daemon=True)

    @property
    def refused(self) -> int:
        """Connections answered 503 because every worker was busy."""
        return self._server.refused

    @property
    def timed_out(self) -> int:
        """Connections shut down at their deadline."""
        return self._server.timed_out

    @property
    def serving(self) -> int:
        """Connections a worker is serving now (a connection counts until its worker has closed it)."""
        return self._server.serving

    @property
    def threads(self) -> list[threading.Thread]:
        """The accept thread and the workers: every thread the endpoint runs."""
        return [self._thread, *self._server.threads]

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"{self.scheme}://{host}:{self.port}"

    def start(self) -> None:
        if self.live is not None:
            self.live.start()
        self._thread.start()

    def stop(self) -> None:
        self._server.shutdown()
        self._server.server_close()
        self._thread.join(timeout=5)
        if self.live is not None:
            self.live.stop()


class _Routes:
    def __init__(
        self,
        metrics: Callable[[], str],
        health: Callable[[], tuple[bool, dict[str, Any]]],
        live: LiveView | None,
        auth: Authenticator | None,
        secure: bool,
    ) -> None:
        self.metrics, self.health, self.live, self.auth, self.secure = metrics, health, live, auth, secure

    def answer(self, target: str, headers: Any) -> Response:
        parts = urllib.parse.urlsplit(target)
        path, query = parts.path, urllib.parse.parse_qs(parts.query)
        if self.auth is not None and not self.auth.allows(headers):
            given = (query.get("token") or [""])[0]
            if self.auth.token and given and hmac.compare_digest(given.encode(), self.auth.token.encode()):
                rest = urllib.parse.urlencode([(k, v) for k, vs in query.items() if k != "token" for v in vs])
                cookie = f"{COOKIE}={given}; Path=/; HttpOnly; SameSite=Strict" + ("; Secure" if self.secure else "")
                return (
                    303,
                    "text/plain",
                    b"see the page\n",
                    {"Location": path + (f"?{rest}" if rest else ""), "Set-Cookie": cookie},
                )
            body = b"authentication required: a bearer token (or ?token=) or the basic credentials\n"
            return 401, "text/plain", body, {"WWW-Authenticate": self.auth.challenge()}
        if path == "/metrics":
            return 200, METRICS_TYPE, self.metrics().encode(), {}
        if path in ("/health", "/healthz"):
            ok, doc = self.health()
            body = (json.dumps(doc, indent=1, sort_keys=True, default=str) + "\n").encode()
            return 200 if ok else 503, "application/json", body, {}
        if self.live is not None:
            if path in ("/", "/index.html"):
                return 200, "text/html; charset=utf-8", PAGE.encode(), {"Cache-Control": "no-store"}
            if path == "/live.json":
                body = json.dumps(self.live.state(), default=str).encode()
                return 200, "application/json", body, {"Cache-Control": "no-store"}
            picture = self._picture(path)
            if picture is not None:
                return picture
        known = "/, /live.json, /metrics or /health" if self.live is not None else "/metrics or /health"
        return 404, "text/plain", f"not found: try {known}\n".encode(), {}

    def _picture(self, path: str) -> Response | None:
        """``/live/ID/WHICH.jpg``: the JPEG, or 404 when the target has left the ring."""
        head, _, name = path.rpartition("/")
        prefix, _, quoted = head.partition("/live/")
        if prefix or not quoted or not name.endswith(".jpg"):
            return None
        assert self.live is not None
        with contextlib.suppress(ValueError):
            jpeg = self.live.picture(urllib.parse.unquote(quoted), name.removesuffix(".jpg"))
            if jpeg is not None:
                return 200, "image/jpeg", jpeg, {"Cache-Control": "private, max-age=3600"}
        return 404, "text/plain", b"no such picture: the target has left the live view\n", {}
