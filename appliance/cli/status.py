"""``gangue status``: the running service's health, asked at its ``/health`` endpoint, one fact per line.

The address comes from the configuration's ``service.http`` (a service bound to every address is asked on
loopback) or from ``--url``. The first line is ``status: ok``, ``status: degraded``, ``status: hung`` or
``status: down``; the lines after it say why: what is degraded, the stalled threads, the PLC link, the belt,
the camera, the disk, the latched fault bits and the target counters. Exit 0 ok, 1 degraded or hung
(the service answers), 69 (EX_UNAVAILABLE) when nothing answers.
"""

from __future__ import annotations

import argparse
import ipaddress
import json
import urllib.error
import urllib.parse
import urllib.request
from pathlib import Path
from typing import Any

from appliance.base.errors import ConfigError, GangueError
from appliance.cli.args import positive_float
from appliance.cli.exits import EX_UNAVAILABLE, EXIT_FAILED, EXIT_OK

# The configuration an installed sorter runs with (the unit's ExecStart): asked when no option is given.
DEFAULT_CONFIG = Path("/etc/gangue/appliance.yaml")
# A health document is built from counters in memory: a service that takes longer is as good as down.
TIMEOUT_S = 5.0
# The service's counters an operator looks at first, in this order; the other ones follow.
MAIN_COUNTERS = ("claimed", "located", "not_found", "failed", "written", "acked", "dropped")


class Unreachable(GangueError):
    """Nothing answers at the health endpoint's address (or not with a health document)."""


def health_url(args: argparse.Namespace) -> str:
    """The ``/health`` URL to ask: ``--url``, else the configuration's ``service.http``, else the default port."""
    return _endpoint(args)[0]


def _endpoint(args: argparse.Namespace) -> tuple[str, str | None]:
    """The ``/health`` URL and the access token to send (``--token-file``, else the configuration's
    ``service.http.auth.token_file``; None: none)."""
    token_file: Path | None = getattr(args, "token_file", None)
    if args.url:
        parts = urllib.parse.urlsplit(args.url if "://" in args.url else f"http://{args.url}")
        if parts.scheme not in ("http", "https") or not parts.netloc:
            raise GangueError(f"--url: expected http://HOST:PORT[/health], got {args.url!r}")
        path = parts.path if parts.path not in ("", "/") else "/health"
        url = urllib.parse.urlunsplit((parts.scheme, parts.netloc, path, "", ""))
        return url, _token(token_file, "--token-file") if token_file else None
    config: Path | None = args.config
    if config is None and DEFAULT_CONFIG.is_file():
        config = DEFAULT_CONFIG
    if config is None:
        from appliance.config import HttpSettings

        http = HttpSettings()
    else:
        http = _http_settings(config)
    scheme = "https" if http.tls.cert_file is not None else "http"
    url = f"{scheme}://{_connect_host(http.host)}:{http.port}/health"
    if token_file is not None:
        return url, _token(token_file, "--token-file")
    if http.auth.token_file is not None:
        return url, _token(Path(http.auth.token_file), "service.http.auth.token_file")
    return url, None


def _token(path: Path, what: str) -> str:
    """The first line of the token file ``path`` (named ``what`` in the error)."""
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise GangueError(f"{what}: {path}: cannot read: {getattr(exc, 'strerror', None) or exc}") from None
    token = lines[0].strip() if lines else ""
    if not token:
        raise GangueError(f"{what}: {path}: empty, the first line is the token")
    return token


def _http_settings(path: Path) -> Any:
    """The ``service.http`` section of ``path`` (only that section is read: status asks, it does not start)."""
    from appliance.base.settings import build
    from appliance.config import HttpSettings, read_config_file

    data = read_config_file(path)
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(str(path), "", f"top level must be a mapping, got {type(data).__name__}")
    service = data.get("service") or {}
    if not isinstance(service, dict):
        raise ConfigError(str(path), "service", f"expected a mapping, got {type(service).__name__}")
    http = build(HttpSettings, service.get("http") or {}, file=str(path), key="service.http", base_dir=path.parent)
    if not http.enabled:
        raise ConfigError(str(path), "service.http.enabled", "false: the service serves no health endpoint")
    if http.port == 0:
        raise ConfigError(
            str(path), "service.http.port", "0 (the service picks a free port and logs it): give --url instead"
        )
    return http


def _connect_host(host: str) -> str:
    """Where to ask a service bound to ``host``: loopback for a wildcard address, IPv6 in brackets."""
    try:
        ip = ipaddress.ip_address(host)
    except ValueError:
        return host  # a host name
    if ip.is_unspecified:
        return "127.0.0.1" if ip.version == 4 else "[::1]"
    return f"[{ip}]" if ip.version == 6 else str(ip)


def fetch_health(url: str, timeout_s: float = TIMEOUT_S, token: str | None = None) -> tuple[int, dict[str, Any]]:
    """(HTTP status, health document); ``Unreachable`` when nothing, or something else, answers."""
    request = urllib.request.Request(url, headers={"Authorization": f"Bearer {token}"} if token else {})
    try:
        with urllib.request.urlopen(request, timeout=timeout_s) as resp:
            code, body = resp.status, resp.read()
    except urllib.error.HTTPError as exc:  # 503: degraded or hung, with the document
        code, body = exc.code, exc.read()
        if code == 401:
            need = "a different token" if token else "a token: --token-file FILE, or the configuration's auth"
            raise Unreachable(f"{url}: HTTP 401, the endpoint asks for {need}") from None
    except (urllib.error.URLError, OSError) as exc:
        reason = getattr(exc, "reason", exc)
        raise Unreachable(f"{url}: no answer: {getattr(reason, 'strerror', None) or reason}") from None
    try:
        doc = json.loads(body)
    except ValueError:
        doc = None
    if not isinstance(doc, dict) or "status" not in doc:
        first = body.decode("utf-8", "replace").strip().splitlines()[:1]
        raise Unreachable(f"{url}: HTTP {code}, not a gangue health document: {first[0] if first else 'empty'!r}")
    return code, doc


def describe(doc: dict[str, Any], url: str, code: int) -> list[str]:
    """The lines ``gangue status`` prints for a health document: the verdict first, then one fact a line."""
    lines = [f"status: {doc.get('status')} ({url}, HTTP {code})"]
    lines += [f"degraded: {why}" for why in doc.get("degraded", [])]
    ages = doc.get("thread_age_s", {})
    busy = doc.get("busy", {})
    for name in doc.get("stalled_threads", []):
        age = ages.get(name)
        since = f"no progress for {age:g} s" if isinstance(age, int | float) else "not running"
        doing = f", busy with {busy[name]}" if busy.get(name) else ""
        lines.append(f"stalled thread: {name} ({since}{doing})")
    uptime = doc.get("uptime_s", 0.0)
    lines.append(
        f"service: {'ready' if doc.get('ready') else 'not ready'}, "
        f"{'claiming' if doc.get('claiming') else 'not claiming'}, up {uptime:g} s, locator {doc.get('locator')}"
    )
    plc = doc.get("plc")
    if isinstance(plc, dict):
        link = "connected" if plc.get("connected") else "not connected"
        lines.append(
            f"plc: {plc.get('backend')} {link}, {plc.get('queued')} queued, {plc.get('in_flight')} in flight, "
            f"{plc.get('written')} written, {plc.get('acked')} acked, {plc.get('dropped')} dropped, "
            f"{plc.get('reconnects')} reconnects" + ("" if plc.get("journal_ok", True) else ", journal not writable")
        )
    belt = doc.get("belt")
    if isinstance(belt, dict):
        lines.append(f"belt: {belt.get('state')}, {belt.get('speed_mm_s')} mm/s")
    if "camera_ok" in doc:
        lines.append(f"camera: {'ok' if doc['camera_ok'] else 'failing'}")
    disk = doc.get("disk")
    if isinstance(disk, dict):
        free = ", ".join(f"{where} {int(n) // 2**20} MiB free" for where, n in disk.get("free_bytes", {}).items())
        paused = ", claims paused" if disk.get("claims_paused") else ""
        errors = disk.get("spool_write_errors") or 0
        lines.append(
            f"disk: {free or 'not measured yet'}{paused}" + (f", {errors} spool write errors" if errors else "")
        )
    faults = doc.get("fault_bits", [])
    lines.append(f"fault bits: {', '.join(faults) if faults else 'none'}")
    counters: dict[str, int] = doc.get("counters", {})
    ordered = [k for k in MAIN_COUNTERS if k in counters] + sorted(k for k in counters if k not in MAIN_COUNTERS)
    shown = ", ".join(f"{counters[k]} {k.replace('_', ' ')}" for k in ordered)
    lines.append(f"targets: {shown or 'none yet'}")
    return lines


def cmd_status(args: argparse.Namespace) -> int:
    url, token = _endpoint(args)
    try:
        code, doc = fetch_health(url, args.timeout, token)
    except Unreachable as exc:
        print(f"status: down ({exc})")
        return EX_UNAVAILABLE
    if args.json:
        print(json.dumps(doc, sort_keys=True))
    else:
        for line in describe(doc, url, code):
            print(line)
    return EXIT_OK if doc.get("status") == "ok" and code == 200 else EXIT_FAILED


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    status = subparsers.add_parser(
        "status",
        help="the running service's health (its /health endpoint): ok, degraded, hung or down and why; "
        "exit 0 ok, 1 degraded or hung, 69 down",
    )
    where = status.add_mutually_exclusive_group()
    where.add_argument(
        "--config",
        type=Path,
        help=f"the service's configuration: its service.http address is asked (default {DEFAULT_CONFIG} if it "
        "exists, else 127.0.0.1:9310)",
    )
    where.add_argument("--url", help="the health endpoint, http://HOST:PORT (or .../health)")
    status.add_argument(
        "--timeout",
        type=positive_float,
        default=TIMEOUT_S,
        help=f"seconds to wait for the answer (default {TIMEOUT_S:g})",
    )
    status.add_argument(
        "--token-file",
        type=Path,
        help="file whose first line is the endpoint's access token (default: the configuration's "
        "service.http.auth.token_file, if any)",
    )
    status.add_argument("--json", action="store_true", help="print the health document itself")
    status.set_defaults(func=cmd_status)
