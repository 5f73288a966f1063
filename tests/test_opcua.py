"""The OPC UA server, read with asyncua's own client on 127.0.0.1.

A subscriber sees a demo run's counters and last targets, and they match the demo's summary; writes and
node management are refused; a secure endpoint takes only Basic256Sha256 with the configured user; an
endpoint beyond loopback without security and a user is refused at configuration.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import socket
import threading
import time
from datetime import UTC
from pathlib import Path
from typing import Any

import pytest
from asyncua import Client, ua
from asyncua.crypto.cert_gen import setup_self_signed_certificate
from cryptography.x509.oid import ExtendedKeyUsageOID

from appliance.base.errors import ConfigError
from appliance.base.paths import REPO_ROOT
from appliance.cli import main
from appliance.config import load_config
from appliance.service.status_words import FAULT_BITS as SERVICE_FAULT_BITS
from drivers.opcua.server import NAMESPACE_URI, Layout, OpcUaError, OpcUaServer, Snapshot, TargetRecord
from drivers.opcua.settings import SECURE_KEYS, OpcUaSettings

EXAMPLE = REPO_ROOT / "config" / "appliance.example.yaml"
TARGETS = 5


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Latest:
    """Subscription handler: the latest value of every monitored node, by its browse path."""

    def __init__(self, paths: dict[Any, str]) -> None:
        self.paths = paths
        self.values: dict[str, Any] = {}

    def datachange_notification(self, node: Any, val: Any, data: Any) -> None:
        self.values[self.paths[node.nodeid]] = val


async def variables(client: Client) -> dict[str, Any]:
    """Every variable under Objects/Gangue: 'Counters/Located' -> node."""
    idx = await client.get_namespace_index(NAMESPACE_URI)
    root = await client.nodes.objects.get_child([f"{idx}:Gangue"])
    out: dict[str, Any] = {}

    async def walk(node: Any, prefix: str) -> None:
        for child in await node.get_children():
            name = (await child.read_browse_name()).Name
            if await child.read_node_class() == ua.NodeClass.Variable:
                out[prefix + name] = child
            else:
                await walk(child, f"{prefix}{name}/")

    await walk(root, "")
    return out


async def connect(url: str, deadline: float) -> Client:
    while True:
        client = Client(url, timeout=2)
        try:
            await client.connect()
            return client
        except (OSError, TimeoutError, ua.UaError):
            if time.monotonic() > deadline:
                raise
            await asyncio.sleep(0.2)


async def watch_demo(url: str, demo: threading.Thread) -> tuple[dict[str, Any], list[str]]:
    """Subscribe to every variable while the demo runs; try writes on the way. (latest values, refusals)."""
    client = await connect(url, time.monotonic() + 120)
    nodes = await variables(client)
    latest = Latest({n.nodeid: path for path, n in nodes.items()})
    sub = await client.create_subscription(50, latest)
    await sub.subscribe_data_change(list(nodes.values()))
    refusals = []
    for path, value, vtype in (("Counters/Located", 999, ua.VariantType.UInt64), ("Config/Hash", "x", None)):
        try:
            await nodes[path].write_value(ua.Variant(value, vtype) if vtype else value)
        except ua.UaStatusCodeError as exc:
            refusals.append(type(exc).__name__)
    try:
        await client.nodes.objects.add_folder(2, "Intruder")
    except ua.UaStatusCodeError as exc:
        refusals.append(type(exc).__name__)
    while demo.is_alive():
        await asyncio.sleep(0.1)
    with contextlib.suppress(Exception):  # the server has closed with the demo's service
        await client.disconnect()
    return latest.values, refusals


@pytest.mark.slow
def test_a_demo_run_is_seen_over_opcua_as_its_summary_says(capsys: pytest.CaptureFixture[str]) -> None:
    url = f"opc.tcp://127.0.0.1:{free_port()}"
    rc: list[int] = []
    argv = ["demo", "--targets", str(TARGETS), "--seed", "2", "--quiet", "--opcua", url]
    demo = threading.Thread(target=lambda: rc.append(main([*argv, "--set", "opcua.update_period_s=0.1"])))
    t0 = time.time()
    demo.start()
    values, refusals = asyncio.run(watch_demo(url, demo))
    demo.join()
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert rc == [0], summary

    assert refusals == ["BadUserAccessDenied"] * 3  # value writes and node management alike
    counters = {k.removeprefix("Counters/"): v for k, v in values.items() if k.startswith("Counters/")}
    for node, key in (("Claimed", "claimed"), ("Located", "located"), ("NotFound", "not_found")):
        assert counters[node] == summary[key], (node, counters, summary)
    for node, key in (("Written", "written"), ("Acked", "acked"), ("Dropped", "dropped")):
        assert counters[node] == summary[key], (node, counters, summary)
    assert counters["Acked"] >= 1  # an idle machine delivers each one; a loaded one most
    refused = summary["refused"]
    assert counters["Refused/Overload"] == refused.get("overload", 0)
    assert counters["Refused/StaleEncoder"] == refused.get("stale_encoder", 0)
    assert values["LastTargets/Received"] == TARGETS

    slots = [f"LastTargets/Target{k:02d}" for k in range(10)]
    ids = [values[f"{s}/Id"] for s in slots]
    assert sorted(ids[:TARGETS]) == [f"t{i:05d}" for i in range(TARGETS)] and ids[TARGETS:] == [""] * 5
    times = [values[f"{s}/Time"] for s in slots[:TARGETS]]
    assert times == sorted(times, reverse=True)  # Target00 is the newest
    assert all(t0 - 1 < t.replace(tzinfo=UTC).timestamp() < time.time() for t in times)
    results = [values[f"{s}/Result"] for s in slots[:TARGETS]]
    assert results.count("acked") == summary["acked"] and results.count("not_found") == summary["not_found"]
    for s, result in zip(slots[:TARGETS], results, strict=True):
        pose = [values[f"{s}/{f}"] for f in ("X", "Y", "Angle", "Length", "Width")]
        if result == "acked":
            assert values[f"{s}/Reason"] == ""
            assert all(math.isfinite(v) for v in pose) and pose[3] >= pose[4] > 20.0, pose  # rocks of 50-220 mm
        else:
            assert values[f"{s}/Reason"], s  # refused or not found: says why

    assert values["Status/State"] in ("ok", "degraded") and values["Status/Ready"] is True
    bits = {k.removeprefix("Faults/"): v for k, v in values.items() if isinstance(v, bool) and k.startswith("Faults/")}
    assert len(bits) == len(SERVICE_FAULT_BITS), sorted(bits)  # one Boolean per fault bit of the status word
    assert sorted(values["Faults/Active"]) == sorted(k for k, v in bits.items() if v)
    assert (values["Faults/Word"] == 0) == (not values["Faults/Active"])
    assert len(values["Config/Hash"]) == 16 and values["Config/MapVersion"] >= 1


def make_certificate(directory: Path, name: str, uri: str, use: Any) -> tuple[Path, Path]:
    cert, key = directory / f"{name}.der", directory / f"{name}.pem"
    asyncio.run(
        setup_self_signed_certificate(key, cert, uri, "localhost", [use], {"commonName": name, "organizationName": "t"})
    )
    return cert, key


class FixedState:
    def __init__(self) -> None:
        self.calls = 0

    def __call__(self) -> Snapshot:
        self.calls += 1
        return Snapshot("degraded", ("PLC link down",), True, faults=frozenset({"Camera"}), counters={"Located": 7})


LAYOUT = Layout(
    faults=[("Camera", "camera"), ("Disk", "disk")],
    counters=[("Located", "located"), ("Refused/Overload", "overload")],
    config=[("Hash", "0123456789abcdef", "hash"), ("MapVersion", 1, "map")],
)


async def read_secure(url: str, client_cert: tuple[Path, Path], user: str, password: str) -> dict[str, Any]:
    client = Client(url, timeout=5)
    client.application_uri = "urn:test:scada"
    await client.set_security_string(f"Basic256Sha256,SignAndEncrypt,{client_cert[0]},{client_cert[1]}")
    client.set_user(user)
    client.set_password(password)
    async with client:
        nodes = await variables(client)
        out = {p: await nodes[p].read_value() for p in ("Status/State", "Status/Reasons", "Counters/Located")}
        out.update({p: await nodes[p].read_value() for p in ("Faults/Camera", "Faults/Disk")})
        out["Id"] = await nodes["LastTargets/Target00/Id"].read_value()
        out["Reason1"] = await nodes["LastTargets/Target01/Reason"].read_value()
        try:
            await nodes["Status/State"].write_value("ok")
        except ua.UaStatusCodeError as exc:
            out["write"] = type(exc).__name__
    return out


async def refused(url: str, client_cert: tuple[Path, Path] | None, user: str, password: str) -> str:
    client = Client(url, timeout=5)
    client.application_uri = "urn:test:scada"
    if client_cert is not None:
        await client.set_security_string(f"Basic256Sha256,SignAndEncrypt,{client_cert[0]},{client_cert[1]}")
    if user:
        client.set_user(user)
        client.set_password(password)
    try:
        await client.connect()
    except Exception as exc:
        return type(exc).__name__
    await client.disconnect()
    return "connected"


def test_a_secure_endpoint_takes_basic256sha256_and_its_user_only(tmp_path: Path) -> None:
    server_cert = make_certificate(tmp_path, "server", "urn:gangue:appliance:opcua", ExtendedKeyUsageOID.SERVER_AUTH)
    client_cert = make_certificate(tmp_path, "client", "urn:test:scada", ExtendedKeyUsageOID.CLIENT_AUTH)
    (tmp_path / "password").write_text("s3cret\n", encoding="utf-8")
    url = f"opc.tcp://127.0.0.1:{free_port()}"
    settings = OpcUaSettings(
        endpoint=url,
        certificate_file=server_cert[0],
        private_key_file=server_cert[1],
        user="scada",
        password_file=tmp_path / "password",
        last_targets=2,
        update_period_s=0.05,
    )
    state = FixedState()
    server = OpcUaServer(settings, LAYOUT, state)
    server.push(TargetRecord("a1", "not_found", time.time(), reason="few_inliers"))
    server.push(TargetRecord("a2", "acked", time.time(), x_mm=1.0, y_mm=2.0, length_mm=90.0, width_mm=60.0))
    server.start()
    try:
        assert server.listening.is_set(), server.stats()
        got = asyncio.run(read_secure(url, client_cert, "scada", "s3cret"))
        assert got == {
            "Status/State": "degraded",
            "Status/Reasons": ["PLC link down"],
            "Counters/Located": 7,
            "Faults/Camera": True,
            "Faults/Disk": False,
            "Id": "a2",
            "Reason1": "few_inliers",
            "write": "BadUserAccessDenied",
        }
        assert asyncio.run(refused(url, client_cert, "scada", "wrong")) == "BadUserAccessDenied"
        assert asyncio.run(refused(url, client_cert, "", "")) != "connected"  # anonymous
        assert asyncio.run(refused(url, None, "scada", "s3cret")) != "connected"  # no security
        assert server.stats()["running"] and state.calls >= 2 and server.stats()["update_errors"] == 0
    finally:
        server.stop()
    assert not server.stats()["running"]


def test_a_port_in_use_is_refused_at_start_naming_the_endpoint() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        url = f"opc.tcp://127.0.0.1:{s.getsockname()[1]}"
        server = OpcUaServer(OpcUaSettings(endpoint=url), LAYOUT, FixedState())
        with pytest.raises(OpcUaError, match=f"cannot listen on {url}: "):
            server.start()
    assert not server.stats()["running"] and not server.stats()["listening"]


@pytest.mark.parametrize("host", ["0.0.0.0", "192.168.10.5", "scada-gw.plant"])
def test_an_endpoint_beyond_loopback_needs_security_and_a_user(host: str, tmp_path: Path) -> None:
    endpoint = f"opc.tcp://{host}:4840"
    for extra in ({}, {"certificate_file": str(tmp_path / "c.der"), "private_key_file": str(tmp_path / "k.pem")}):
        with pytest.raises(ConfigError) as err:
            load_config(EXAMPLE, {"opcua": {"endpoint": endpoint, **extra}})
        assert err.value.key == "opcua" and "beyond loopback" in str(err.value)
        assert all(k in str(err.value) for k in SECURE_KEYS), str(err.value)
    secure = {
        "certificate_file": str(tmp_path / "c.der"),
        "private_key_file": str(tmp_path / "k.pem"),
        "user": "scada",
        "password_file": str(tmp_path / "pw"),
    }
    assert load_config(EXAMPLE, {"opcua": {"endpoint": endpoint, **secure}}).opcua.secure


@pytest.mark.parametrize(
    ("opcua", "words"),
    [
        ({"endpoint": "http://127.0.0.1:4840"}, "expected opc.tcp://HOST:PORT"),
        ({"endpoint": "opc.tcp://127.0.0.1"}, "no port"),
        ({"endpoint": "opc.tcp://127.0.0.1:4840", "user": "scada", "password_file": "pw"}, "encrypted channel"),
        ({"endpoint": "opc.tcp://127.0.0.1:4840", "certificate_file": "c.der"}, "go together"),
    ],
)
def test_bad_opcua_settings_are_refused_naming_the_key(opcua: dict[str, str], words: str) -> None:
    with pytest.raises(ConfigError, match=words) as err:
        load_config(EXAMPLE, {"opcua": opcua})
    assert err.value.key == "opcua"


def test_the_demo_refuses_an_opcua_url_that_is_not_an_endpoint(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["demo", "--targets", "1", "--opcua", "opc.tcp://127.0.0.1"]) != 0
    assert "--opcua 'opc.tcp://127.0.0.1': no port" in capsys.readouterr().err
