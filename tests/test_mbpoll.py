"""From the outside: Debian's ``mbpoll`` (an independent Modbus TCP client) reads the registers while
the appliance's link writes them, and the values decode per the documented map (config/modbus_map.yaml).

Skips with the reason when mbpoll is not installed, except under CI (the CI environment variable set),
where a missing mbpoll FAILS: `make test` installs it (APT_PACKAGES in the Makefile). 127.0.0.1 only.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import time
from collections.abc import Iterator
from typing import Any

import pytest
from plc_support import Recorder, make_target, modbus_settings, wait_until

from drivers.plc.modbus import ModbusPlcLink
from drivers.plc.register_map import PAYLOAD_FIELDS, from_registers
from drivers.plc.settings import WordOrder
from simulator.plc import SimulatedPlc

# "[6]: \t35243 (-30293)": unsigned 16-bit value, mbpoll adds the signed reading above 32767.
_LINE = re.compile(r"^\[(\d+)\]:\s+(-?\d+)(?:\s+\(-?\d+\))?\s*$")


def require_mbpoll() -> str:
    """mbpoll's path; skip without it, but FAIL under CI (called in the test body: reported as FAILED)."""
    path = shutil.which("mbpoll")
    if path is None:
        if os.environ.get("CI"):
            pytest.fail("mbpoll is not installed but CI is set: `make test` installs it (apt-get install mbpoll)")
        pytest.skip("mbpoll not installed (apt-get install mbpoll, or `make test` as root); under CI this fails")
    return path


def poll(
    mbpoll: str, port: int, start: int, count: int, *, kind: str = "4", big_endian: bool = False
) -> dict[int, int]:
    """One mbpoll read of ``count`` values from 0-based address ``start``: {address: value}."""
    cmd = [mbpoll, "-m", "tcp", "-a", "1", "-0", "-1", "-r", str(start), "-c", str(count), "-t", kind]
    cmd += ["-p", str(port)]
    if big_endian:
        cmd.append("-B")
    out = subprocess.run([*cmd, "127.0.0.1"], capture_output=True, text=True, timeout=10, check=False)
    assert out.returncode == 0, f"{' '.join(cmd)}: {out.stdout}{out.stderr}"
    values = {int(m[1]): int(m[2]) for line in out.stdout.splitlines() if (m := _LINE.match(line.strip()))}
    assert len(values) == count, out.stdout
    return values


@pytest.fixture
def running(request: pytest.FixtureRequest) -> Iterator[tuple[SimulatedPlc, ModbusPlcLink, Recorder]]:
    word_order: WordOrder = request.param
    plc = SimulatedPlc(word_order=word_order, encoder=lambda: 0x89ABCDEF, heartbeat_period_s=0.05)
    plc.ack_enabled = False  # slots keep their targets (valid = 1) for the outside reader
    plc.start()
    link = ModbusPlcLink(modbus_settings(plc.port, word_order=word_order))
    rec = Recorder()
    link.add_listener(rec)
    link.start()
    try:
        yield plc, link, rec
    finally:
        link.shutdown()
        plc.stop()


@pytest.mark.parametrize("running", ["ABCD", "CDAB"], indirect=True)
def test_mbpoll_reads_what_the_appliance_writes(running: tuple[Any, ModbusPlcLink, Recorder]) -> None:
    mbpoll = require_mbpoll()
    plc, link, rec = running
    rmap, wo = plc.map, plc.word_order
    status = rmap.register("appliance_status")
    link.set_status(status.mask("running") | status.mask("ready") | status.mask("belt_moving"), 0b10001)
    code = rmap.register("appliance_error").code("stale_encoder")
    assert code is not None
    link.set_counters(code, {"located": 0x12345678, "refused_stale_encoder": 2**32 + 9})
    targets = [make_target(i) for i in (3, 8, 21, 34)]
    for t in targets:
        link.submit(t)
    assert wait_until(lambda: len(rec.of("written")) == 4)
    assert wait_until(lambda: plc.read_register("appliance_faults") == 0b10001)

    def reg(values: dict[int, int], name: str) -> int:
        r = rmap.register(name)
        return from_registers([values[a] for a in range(r.address, r.address + r.width)], r.type, wo)

    assert wait_until(lambda: plc.read_register("count_located") == 0x12345678)
    top = max(r.address + r.width for r in rmap.registers)
    head = poll(mbpoll, plc.port, 0, top)
    assert reg(head, "appliance_status") == 0b100011
    assert reg(head, "protocol_version") == rmap.version
    assert reg(head, "appliance_error") == code
    assert reg(head, "count_located") == 0x12345678  # 32-bit, in the configured word order
    assert reg(head, "count_refused_stale_encoder") == 9  # wrapped modulo 2**32
    assert reg(head, "count_acked") == 0
    assert reg(head, "appliance_faults") == 0b10001
    assert reg(head, "plc_command") == rmap.register("plc_command").mask("enable")
    assert reg(head, "encoder_count") == 0x89ABCDEF  # 32-bit, in the configured word order
    time.sleep(0.2)
    assert reg(poll(mbpoll, plc.port, 0, 8), "appliance_heartbeat") != reg(head, "appliance_heartbeat")  # live

    # mbpoll's own 32-bit decoding agrees: -B reads ABCD (high word first), without it CDAB.
    enc = rmap.register("encoder_count")
    as_int = poll(mbpoll, plc.port, enc.address, 1, kind="4:int", big_endian=(wo == "ABCD"))
    assert as_int[enc.address] & 0xFFFF_FFFF == 0x89ABCDEF

    box = rmap.mailbox
    mailbox = poll(mbpoll, plc.port, box.base_address, box.slots * box.stride)
    by_seq = {e.seq: e.target for e in rec.of("written")}
    seen = set()
    for slot in range(box.slots):

        def field(name: str, slot: int = slot) -> int:
            f = box.field(name)
            at = box.address(slot, name)
            return from_registers([mailbox[a] for a in range(at, at + f.width)], f.type, wo)

        seq = field("seq")
        assert field("valid") == 1 and field("ack") == 0  # written, not yet consumed
        t = by_seq[seq]
        for name, attr in PAYLOAD_FIELDS.items():
            scale = box.field(name).scale
            assert field(name) * scale == pytest.approx(getattr(t, attr), abs=scale / 2 + 1e-9), name
        x = box.field("x")
        x_int = poll(mbpoll, plc.port, box.address(slot, "x"), 1, kind="4:int", big_endian=(wo == "ABCD"))
        assert x_int[box.address(slot, "x")] * x.scale == pytest.approx(t.x_mm, abs=0.05 + 1e-9)  # signed i32
        seen.add(t.target_id)
    assert seen == {t.target_id for t in targets}
