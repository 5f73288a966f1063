"""Simulated robot PLC (and encoder node) on a python-can bus, speaking the frames of ``config/gangue.dbc``.

The ``virtual`` interface by default: in-process only, no kernel module, nothing leaves the process.
One thread owns the bus. The robot program:

- collects GRASP_POSITION and GRASP_SHAPE by seq; on GRASP_COMMIT it takes the target if both parts
  of that seq are there (a ``Receipt``) and answers GRASP_ACK ACCEPTED after ``ack_delay_s``; parts
  missing: INCOMPLETE; a seq it consumed before (retentive memory of the last 256, kept across
  ``restart()``): DUPLICATE, counted in ``redelivered``, never received twice;
- sends PLC_HEARTBEAT (counter, ``enable``, ``reset_faults``, ``last_seq``, ``protocol_version``: the
  register map's version unless set otherwise) every ``heartbeat_period_s``;
- as the encoder node, sends ENCODER_COUNT with ``encoder()`` every ``encoder_period_s``.

Faults: ``ack_enabled = False`` (takes nothing, answers nothing), ``ack_delay_s`` (slow robot),
``heartbeat_enabled = False`` (silent PLC), ``restart()`` (volatile state lost, retentive kept),
``send_garbage()`` (malformed frames of known identifiers, an unknown identifier, an error frame),
``error_frame()`` and ``bus_off()`` (error frames as SocketCAN reports them).
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can

from drivers.plc.dbc import (
    CAN_ERR_BUSOFF,
    CAN_ERR_CRTL,
    ApplianceHeartbeat,
    GangueDbc,
    MalformedFrameError,
    TargetPart,
    assemble_target,
    load_dbc,
)
from drivers.plc.settings import BUILTIN_DBC
from simulator.robot import SimulatedRobot

RETAINED_SEQS = 256


class SimulatedCanPlc(SimulatedRobot):
    thread_name = "sim-can-plc"
    title = "simulated CAN PLC"
    start_timeout_s = 5.0
    stop_timeout_s = 5.0

    def __init__(
        self,
        channel: str,
        *,
        interface: str = "virtual",
        dbc: str | Path | GangueDbc = BUILTIN_DBC,
        encoder: Callable[[], int] | None = None,
        encoder_period_s: float = 0.005,
        heartbeat_period_s: float = 0.05,
        ack_delay_s: float = 0.0,
    ) -> None:
        super().__init__(encoder=encoder, ack_delay_s=ack_delay_s, heartbeat_period_s=heartbeat_period_s)
        self.dbc = dbc if isinstance(dbc, GangueDbc) else load_dbc(dbc)
        self.channel = channel
        self.interface = interface
        self.encoder_period_s = encoder_period_s
        self.heartbeat_enabled = True
        self.enable = True
        self.reset_faults = False
        self.protocol_version = self.dbc.register_map.version
        self._consumed: deque[int] = deque(maxlen=RETAINED_SEQS)  # retentive
        self._last_seq = 0  # retentive
        self._malformed = 0
        self._appliance: ApplianceHeartbeat | None = None
        self._bus: Any = None
        self._outgoing: deque[can.Message] = deque()  # injected frames, sent by the thread

    # -------------------------------------------------------------------------- observation

    @property
    def appliance_heartbeat(self) -> ApplianceHeartbeat | None:
        """The last APPLIANCE_HEARTBEAT received (counter, status and fault words)."""
        with self._lock:
            return self._appliance

    # ------------------------------------------------------------------------------- faults

    def inject(self, msg: can.Message) -> None:
        """Send any frame from the PLC's node (sent by the PLC thread, in order)."""
        with self._lock:
            self._outgoing.append(msg)

    def error_frame(self, error_class: int = CAN_ERR_CRTL, data: bytes = b"\x00\x04") -> None:
        """An error frame as SocketCAN delivers it (class bits in the identifier; default: controller warning)."""
        self.inject(can.Message(arbitration_id=error_class, is_error_frame=True, data=data, is_extended_id=False))

    def bus_off(self) -> None:
        self.error_frame(CAN_ERR_BUSOFF, b"")

    def send_garbage(self) -> dict[str, int]:
        """Frames the appliance must count and survive; returns how many of each kind were sent."""
        ids = self.dbc.ids
        frames = [
            can.Message(arbitration_id=ids["GRASP_ACK"], data=b"\x01\x00", is_extended_id=False),  # short
            can.Message(arbitration_id=ids["GRASP_ACK"], data=b"\x01\x00\x07", is_extended_id=False),  # result 7
            can.Message(arbitration_id=ids["GRASP_ACK"], data=b"\x00\x00\x00", is_extended_id=False),  # seq 0
            can.Message(arbitration_id=ids["PLC_HEARTBEAT"], data=b"\xff", is_extended_id=False),  # short
            can.Message(arbitration_id=ids["PLC_HEARTBEAT"], data=bytes(9)[:8], is_extended_id=False),  # long
            can.Message(arbitration_id=ids["ENCODER_COUNT"], data=b"\x01\x02", is_extended_id=False),  # short
            can.Message(arbitration_id=0x7FF, data=b"\xde\xad\xbe\xef\x00\x11\x22\x33", is_extended_id=False),
        ]
        for f in frames:
            self.inject(f)
        self.error_frame()
        return {"link_malformed": 5, "encoder_malformed": 1, "foreign": 1, "error_frames": 1}

    # ------------------------------------------------------------------------------ thread

    def _thread_main(self) -> None:
        bus = can.Bus(interface=self.interface, channel=self.channel)
        self._bus = bus
        parts: dict[int, dict[str, TargetPart]] = {}
        acks: list[tuple[float, int, str]] = []  # (due, seq, result); volatile
        heartbeat, next_hb, next_enc = 0, 0.0, 0.0
        self._ready.set()
        try:
            while not self._stopping.is_set():
                now = time.monotonic()
                if self.heartbeat_enabled and now >= next_hb:
                    heartbeat = (heartbeat + 1) & 0xFFFF
                    cmd = self._command()
                    with self._lock:
                        last = self._last_seq
                    hb = self.dbc.encode_plc_heartbeat(heartbeat, cmd, last, self.protocol_version)
                    self._send("PLC_HEARTBEAT", hb)
                    next_hb = now + self.heartbeat_period_s
                if self.encoder is not None and now >= next_enc:
                    count = int(self.encoder()) & 0xFFFF_FFFF
                    self._send("ENCODER_COUNT", self.dbc.encode_encoder(count))
                    next_enc = max(next_enc + self.encoder_period_s, now)  # steady rate, no burst catch-up
                due = [a for a in acks if a[0] <= now]
                for a in due:
                    acks.remove(a)
                    self._send("GRASP_ACK", self.dbc.encode_ack(a[1], a[2]))
                while True:
                    with self._lock:
                        if not self._outgoing:
                            break
                        out = self._outgoing.popleft()
                    bus.send(out)
                rx = bus.recv(timeout=0.001)
                while rx is not None:
                    self._on_frame(rx, parts, acks)
                    rx = bus.recv(timeout=0)
        finally:
            self._bus = None
            bus.shutdown()

    def _seen(self, slot: int, seq: int) -> bool:
        return seq in self._consumed

    def _retain(self, slot: int, seq: int) -> None:
        self._consumed.append(seq)
        self._last_seq = seq

    def _command(self) -> int:
        bits = self.dbc.word_bits["plc_command"]
        cmd = 0
        if self.enable and "enable" in bits:
            cmd |= 1 << bits["enable"]
        if self.reset_faults and "reset_faults" in bits:
            cmd |= 1 << bits["reset_faults"]
        return cmd

    def _send(self, name: str, data: bytes) -> None:
        self._bus.send(can.Message(arbitration_id=self.dbc.ids[name], data=data, is_extended_id=False))

    def _on_frame(
        self, msg: can.Message, parts: dict[int, dict[str, TargetPart]], acks: list[tuple[float, int, str]]
    ) -> None:
        if msg.is_error_frame or msg.is_remote_frame:
            return
        try:
            decoded = self.dbc.decode(msg.arbitration_id, bytes(msg.data))
        except MalformedFrameError:
            with self._lock:
                self._malformed += 1
            return
        now = time.monotonic()
        if isinstance(decoded, ApplianceHeartbeat):
            with self._lock:
                self._appliance = decoded
            return
        if not isinstance(decoded, TargetPart) or not self.ack_enabled:
            return
        seq = decoded.seq
        if decoded.frame != "GRASP_COMMIT":
            parts.setdefault(seq, {})[decoded.frame] = decoded
            return
        got = parts.pop(seq, {})
        got[decoded.frame] = decoded
        target = assemble_target(got) if {"GRASP_POSITION", "GRASP_SHAPE"} <= set(got) else None
        taken = self._latch(0, seq, target, now)
        result = "ACCEPTED" if taken else "DUPLICATE" if taken is False else "INCOMPLETE"
        acks.append((now + (self.ack_delay_s if result == "ACCEPTED" else 0.0), seq, result))
