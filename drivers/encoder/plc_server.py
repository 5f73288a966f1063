"""The belt encoder count as the PLC writes it into the appliance's own Modbus server (``plc.modbus.role: server``).

There the robot PLC is the Modbus client: it reads its counter and writes ``encoder_count`` into the
appliance. The count is as old as that write, so a sample timestamped when the appliance reads its own
register would look fresh while its value is not. This backend takes no reading: the server's write hook
(``listen_to`` the PLC link's ``ModbusServerTransport``, which the service calls) hands it each write of
both registers of ``encoder_count`` in one request, with the host monotonic time at which the write
arrived, and ``read()`` returns those samples in order, one per write (``self_paced``). A write of half
the count is refused by the server and gives no sample.

The PLC read its counter before its write arrived: earlier by the rest of its scan, its Modbus client's
send, the network and the appliance's own wake-up (its server's thread waits for the interpreter lock, and
for a core). Each sample is stamped with its arrival, and its timestamp uncertainty is

- ``encoder.plc_write_latency_s``: the bound on that delay for a write as quick as the quickest of the
  others, which nothing here can measure;
- plus how much later this write arrived than the others say it should have (``late_s``): compared with
  each of the writes of the last ``WINDOW_S`` (at least the last ``MIN_REFERENCES``, at most the last
  ``MAX_REFERENCES``), the belt's count has moved less since then than the time since then at the belt's
  speed (the median of the count slopes between any two of them, Theil-Sen's estimator). A write held up
  in the PLC, the network or the appliance shows this way, whichever held it;
  a delay that every write of the window shares (a host busy for longer) does not, and counts against
  ``encoder.plc_write_latency_s``.

The tracker weighs that uncertainty against the belt speed (``encoder.max_sample_uncertainty_mm``) and drops
samples less certain than ``encoder.max_sample_uncertainty_s``: a late write is not used, and on a belt too
fast for the bound a frame's count is refused (``stale_encoder``), never guessed.

No write for ``plc.modbus.encoder_timeout_s``: ``read()`` raises ``EncoderStaleError``, the encoder link is
dead (a PLC on a stopped belt still writes the same count).

The service picks this backend when ``encoder.backend`` says ``plc_server``, and when it says ``modbus``
at the address and port of the appliance's own server (``own_server``; ``appliance.config`` resolves it).
"""

from __future__ import annotations

import math
import statistics
import threading
from collections import deque
from itertools import combinations
from typing import TYPE_CHECKING

from appliance.base.counter import wrap_delta
from appliance.base.errors import EncoderError, EncoderStaleError
from appliance.base.net import is_loopback
from drivers.encoder.base import EncoderSample, EncoderSource
from drivers.encoder.settings import EncoderSettings
from drivers.plc.settings import PlcSettings

if TYPE_CHECKING:
    from drivers.plc.modbus_server import ModbusServerTransport

BACKEND = "plc_server"
# Samples not yet taken by read(): about 2 s of writes every millisecond; beyond that the oldest go.
_QUEUE = 2048
_WILDCARDS = frozenset({"", "0.0.0.0", "::"})  # listening on every address
_DEFAULT_TIMEOUT_S = 0.25  # until listen_to: plc.modbus.encoder_timeout_s's default
# A write is compared with those of the last WINDOW_S, and with the last MIN_REFERENCES in any case (after a stall
# of the appliance's longer than the window, the write that waited through it still has the ones before to
# tell), the last MAX_REFERENCES at most (120 slopes a write). The median of the slopes between any two of them
# and the new one outvotes a few late writes, and its long baselines make a few milliseconds of lateness a small
# error of speed. Over 0.1 s a belt's speed changes by its acceleration x 0.1 s: little.
WINDOW_S = 0.1
MIN_REFERENCES = 3
MAX_REFERENCES = 15
# A write with no earlier one within this long (the first, or the first after the PLC was away) cannot be compared:
# its timestamp is not trusted.
UNCOMPARED_S = 1.0


def own_server(encoder: EncoderSettings, plc: PlcSettings) -> bool:
    """Whether ``encoder.backend: modbus`` reads the appliance's own Modbus server: role server, the same port,
    and the server's address, or a loopback address where the server listens on loopback or every address."""
    if encoder.backend != "modbus" or plc.backend != "modbus" or plc.modbus.role != "server":
        return False
    if encoder.modbus.port != plc.modbus.port:
        return False
    host, listen = encoder.modbus.host, plc.modbus.host
    return host == listen or (is_loopback(host) and (is_loopback(listen) or listen in _WILDCARDS))


class PlcServerEncoder(EncoderSource):
    """Samples of the PLC's writes of ``encoder_count`` into the appliance's server, stamped at their arrival."""

    backend_name = BACKEND
    self_paced = True  # read() waits for the next write

    def __init__(self, settings: EncoderSettings) -> None:
        super().__init__(settings)
        self._cond = threading.Condition()
        self._queue: deque[EncoderSample] = deque(maxlen=_QUEUE)
        self._where = "the appliance's Modbus server (not listened to yet)"
        self._timeout_s = _DEFAULT_TIMEOUT_S
        self._bits = 32  # of the count (encoder_count's width, from listen_to)
        self._recent: deque[tuple[float, int]] = deque()  # (arrival, unwrapped count) of the last writes
        self._last_raw: int | None = None
        self.writes = 0  # samples received (under _cond)

    def listen_to(self, server: ModbusServerTransport) -> None:
        """Take every write of ``encoder_count`` into ``server``, the PLC link's transport in role server (named in
        errors; a PLC silent for its ``encoder_timeout_s`` is a dead link)."""
        with self._cond:
            self._where, self._timeout_s = f"the appliance's {server.where}", server.settings.encoder_timeout_s
            self._bits = 16 * server.map.register("encoder_count").width
        server.add_encoder_listener(self.put)

    def put(self, arrived: float, count: int) -> None:
        """The server's write hook (its loop's thread): one write of the whole count, arrived at ``arrived``."""
        with self._cond:
            late = self._late_s(arrived, count)
            sample = EncoderSample(arrived, count, uncertainty_s=self.settings.plc_write_latency_s + late)
            self._queue.append(sample)
            self.writes += 1
            self._cond.notify()

    def _late_s(self, arrived: float, raw: int) -> float:
        """Under _cond: how much later than the recent writes say this one arrived (inf: nothing to compare with)."""
        recent = self._recent
        unwrapped = raw if self._last_raw is None else recent[-1][1] + wrap_delta(raw, self._last_raw, self._bits)
        self._last_raw = raw
        while recent and (arrived - recent[0][0] > WINDOW_S or len(recent) > MAX_REFERENCES):
            if len(recent) <= MIN_REFERENCES:
                break
            recent.popleft()
        refs = [(t, c) for t, c in recent if arrived - t <= UNCOMPARED_S]
        recent.append((arrived, unwrapped))
        points = [*refs, (arrived, unwrapped)]
        slopes = [(c1 - c0) / (t1 - t0) for (t0, c0), (t1, c1) in combinations(points, 2) if t1 > t0]
        if len(refs) < MIN_REFERENCES or len(slopes) < MIN_REFERENCES:
            return math.inf  # too few to outvote one late write
        speed = statistics.median(slopes)
        if speed == 0:
            return 0.0  # a standing belt: however late, the count is the same
        # Counts the belt should have moved since each reference, at its speed, beyond what it did; one count is the
        # counter's own step.
        ahead = 1 if speed > 0 else -1
        behind = max((arrived - t) * abs(speed) - ahead * (unwrapped - c) for t, c in refs)
        return max(0.0, behind - 1) / abs(speed)

    def counters(self) -> dict[str, int]:
        with self._cond:
            return {"plc_writes": self.writes}

    def _read(self) -> EncoderSample:
        with self._cond:
            if not self._cond.wait_for(lambda: self._queue or self._closed, self._timeout_s):
                raise EncoderStaleError(
                    f"no write of encoder_count by the PLC into {self._where} for {self._timeout_s:g} s "
                    "(plc.modbus.encoder_timeout_s)",
                    backend=self.backend_name,
                )
            if not self._queue:
                raise EncoderError("encoder source is shut down", backend=self.backend_name)
            return self._queue.popleft()

    def _shutdown(self) -> None:
        with self._cond:
            self._cond.notify_all()
