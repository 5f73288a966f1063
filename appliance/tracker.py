"""Belt tracking: encoder counts -> belt travel, speed, and when each target reaches the camera.

Raw encoder counts are unsigned ``bits``-wide and wrap. Every sample is unwrapped onto one
continuous count axis (Python ints do not overflow), so differences stay right across the wrap.
"""

from __future__ import annotations

import bisect
import itertools
import math
import threading
from collections import deque
from dataclasses import dataclass
from typing import Any, Literal

from appliance.base.counter import wrap_delta
from appliance.base.settings import setting
from appliance.spool import RecognitionTarget
from drivers.encoder.base import EncoderSample

BeltState = Literal["no_data", "stale", "stopped", "running"]


@dataclass(frozen=True)
class TrackingSettings:
    trigger_line_mm: float = setting(
        0.0, doc="Belt x (sorting frame, mm) at which the predicted target centre triggers the camera"
    )
    encoder_bits: int = setting(32, doc="Width of the encoder counter; counts wrap modulo 2**bits", min=8, max=64)
    speed_window_s: float = setting(0.5, doc="Time window of samples used for the belt speed estimate", min=0.01)
    stopped_below_mm_s: float = setting(2.0, doc="Belt speeds below this count as a stopped belt", min=0)
    encoder_stale_s: float = setting(
        0.5, doc="No encoder sample for this long means the encoder link is dead", min=0.01
    )
    default_target_size_mm: float = setting(
        220.0, doc="Target size assumed when the recognition JSON gives no size_mm", min=10
    )
    max_target_age_s: float = setting(
        120.0, doc="A target that has not reached the trigger line after this long fails as 'expired'", min=1
    )
    search_margin_mm: float = setting(
        90.0,
        doc="Margin around the predicted target box searched in the sorting image; a match whose centre lies "
        "farther than this from the prediction is refused (far_from_prediction): it is a neighbour",
        min=0,
    )
    max_count_gap_s: float = setting(
        0.1,
        doc="A frame's encoder count is trusted only between samples at most this far apart around its "
        "exposure (else the target is refused: stale_encoder)",
        min=0.001,
    )


class EncoderTrack:
    """Thread-safe history of timestamped, unwrapped encoder samples."""

    def __init__(
        self, bits: int = 32, history_s: float = 10.0, speed_window_s: float = 0.5, max_uncertainty_s: float = 1.0
    ) -> None:
        self.bits = bits
        self.max_uncertainty_s = max_uncertainty_s
        self.rejected = 0  # samples dropped for a too uncertain timestamp
        self.modulus = 1 << bits
        self.history_s = history_s
        self.speed_window_s = speed_window_s
        self._times: deque[float] = deque()
        self._counts: deque[int] = deque()
        self._uncertainties: deque[float] = deque()  # each sample's timestamp uncertainty (s)
        self._last_raw: int | None = None
        self._lock = threading.Lock()

    def add(self, sample: EncoderSample) -> None:
        if not 0 <= sample.count < self.modulus:
            raise ValueError(f"encoder count {sample.count} outside [0, 2**{self.bits})")
        if sample.uncertainty_s > self.max_uncertainty_s:
            self.rejected += 1
            return
        with self._lock:
            if self._times and sample.host_time <= self._times[-1]:
                return  # out of order or duplicate: the older reading adds nothing
            if self._last_raw is None:
                unwrapped = sample.count
            else:
                unwrapped = self._counts[-1] + wrap_delta(sample.count, self._last_raw, self.bits)
            self._last_raw = sample.count
            self._times.append(sample.host_time)
            self._counts.append(unwrapped)
            self._uncertainties.append(sample.uncertainty_s)
            horizon = sample.host_time - self.history_s
            while len(self._times) > 2 and self._times[0] < horizon:
                self._times.popleft()
                self._counts.popleft()
                self._uncertainties.popleft()

    def latest(self) -> tuple[float, int] | None:
        with self._lock:
            return (self._times[-1], self._counts[-1]) if self._times else None

    def unwrap(self, raw: int) -> int:
        """Place a raw count (e.g. the one at recognition) on the continuous axis near the latest sample."""
        with self._lock:
            if self._last_raw is None:
                raise LookupError("no encoder sample yet")
            return self._counts[-1] + wrap_delta(raw, self._last_raw, self.bits)

    def wrap(self, unwrapped: float) -> int:
        return round(unwrapped) % self.modulus

    def speed_counts_per_s(self, at: float | None = None) -> float:
        """Least-squares slope of the samples in the speed window ending at ``at`` (default: latest)."""
        with self._lock:
            if len(self._times) < 2:
                return 0.0
            end = self._times[-1] if at is None else at
            i0 = bisect.bisect_left(self._times, end - self.speed_window_s)
            i1 = bisect.bisect_right(self._times, end)
            if i1 - i0 < 2:
                i0, i1 = max(0, i1 - 2), max(2, i1)
            ts = list(itertools.islice(self._times, i0, i1))
            cs = list(itertools.islice(self._counts, i0, i1))
        t_mean = sum(ts) / len(ts)
        c_mean = sum(cs) / len(cs)
        var = sum((t - t_mean) ** 2 for t in ts)
        if var <= 0:
            return 0.0
        return sum((t - t_mean) * (c - c_mean) for t, c in zip(ts, cs, strict=True)) / var

    def count_at(self, t: float) -> float:
        """Unwrapped count at host time ``t``: interpolated between the samples around it, or
        extrapolated from the speed estimate when ``t`` lies outside the history."""
        with self._lock:
            if not self._times:
                raise LookupError("no encoder sample yet")
            i = bisect.bisect_left(self._times, t)
            if 0 < i < len(self._times):
                t0, t1 = self._times[i - 1], self._times[i]
                c0, c1 = self._counts[i - 1], self._counts[i]
                return c0 + (c1 - c0) * (t - t0) / (t1 - t0)
            if i < len(self._times) and self._times[i] == t:
                return float(self._counts[i])
            ref_t, ref_c = (self._times[-1], self._counts[-1]) if i > 0 else (self._times[0], self._counts[0])
        return ref_c + self.speed_counts_per_s(ref_t) * (t - ref_t)

    def count_between_samples(self, t: float, max_gap_s: float, max_error_counts: float = math.inf) -> float | None:
        """Unwrapped count at host time ``t``, interpolated between two samples around it at most
        ``max_gap_s`` apart whose timestamps are certain to ``max_error_counts`` of belt travel (a sample's
        time uncertainty x the belt's speed there: on a fast belt a slightly late reading is far off); None
        when there are no such samples (no sample after ``t`` yet, ``t`` older than the history, the
        samples too sparse or too uncertain): never extrapolated.

        Samples too uncertain are skipped, not dropped: the next frame may find certain ones around it."""
        with self._lock:
            times, counts, unc = self._times, self._counts, self._uncertainties
            i = bisect.bisect_left(times, t)
            lo = bisect.bisect_left(times, t - max_gap_s)
            hi = bisect.bisect_right(times, t + max_gap_s) - 1
            if hi <= lo or not lo <= i <= hi:
                return None
            # The belt's speed around t from the outermost samples within the gap: a few milliseconds of
            # timestamp error over up to 2 x max_gap_s barely move it.
            speed = abs(counts[hi] - counts[lo]) / (times[hi] - times[lo])

            def certain(j: int) -> bool:
                return unc[j] * speed <= max_error_counts

            if times[i] == t and certain(i):
                return float(counts[i])
            j = i - 1
            while j >= lo and not certain(j):
                j -= 1
            k = i
            while k <= hi and not certain(k):
                k += 1
            if j < lo or k > hi or times[k] - times[j] > max_gap_s:
                return None
            t0, t1, c0, c1 = times[j], times[k], counts[j], counts[k]
        return c0 + (c1 - c0) * (t - t0) / (t1 - t0)

    def has_sample_after(self, t: float) -> bool:
        with self._lock:
            return bool(self._times) and self._times[-1] >= t

    def state(self, now: float, stale_s: float, stopped_below_counts_s: float) -> BeltState:
        last = self.latest()
        if last is None:
            return "no_data"
        if now - last[0] > stale_s:
            return "stale"  # the link is dead: a stopped belt still answers with fresh samples
        if abs(self.speed_counts_per_s()) < stopped_below_counts_s:
            return "stopped"
        return "running"


@dataclass(eq=False)  # identity: the field-wise __eq__ would compare the numpy arrays of the target
class TrackedTarget:
    target: RecognitionTarget
    recognition_count: int  # unwrapped
    added_at: float
    prepared: Any = None  # the locator's PreparedTarget, computed off the sorting-time path
    prepare_failed: bool = False  # the preparation raised: the capture tries once more, inline


class Tracker:
    """Predicts where each recognised target is and releases it when it reaches the trigger line.

    Belt frame of the sorting camera: a target at recognition-frame x sits at
    ``x - recognition_offset_mm`` in the sorting frame at the moment of recognition, and then moves
    with the belt by (counts travelled) / counts_per_mm.
    """

    def __init__(
        self,
        track: EncoderTrack,
        counts_per_mm: float,
        recognition_offset_mm: float,
        trigger_line_mm: float,
        max_age_s: float,
    ) -> None:
        self.track = track
        self.counts_per_mm = counts_per_mm
        self.recognition_offset_mm = recognition_offset_mm
        self.trigger_line_mm = trigger_line_mm
        self.max_age_s = max_age_s
        self._pending: list[TrackedTarget] = []
        self._lock = threading.Lock()

    def add(self, target: RecognitionTarget, now: float) -> TrackedTarget:
        tracked = TrackedTarget(target, self.track.unwrap(target.encoder_count), now)
        with self._lock:
            self._pending.append(tracked)
        return tracked

    def pending(self) -> list[TrackedTarget]:
        with self._lock:
            return list(self._pending)

    def predicted_xy(self, tracked: TrackedTarget, count: float) -> tuple[float, float]:
        x_rec, y_rec = tracked.target.belt_xy_mm
        travel = (count - tracked.recognition_count) / self.counts_per_mm
        return (x_rec - self.recognition_offset_mm + travel, y_rec)

    def take_due(self, now: float) -> list[TrackedTarget]:
        """Remove and return the targets whose predicted centre has reached the trigger line."""
        last = self.track.latest()
        if last is None:
            return []
        count = self.track.count_at(now)
        with self._lock:
            due = [t for t in self._pending if self.predicted_xy(t, count)[0] >= self.trigger_line_mm]
            self._pending = [t for t in self._pending if t not in due]
        return due

    def take_expired(self, now: float) -> list[TrackedTarget]:
        with self._lock:
            old = [t for t in self._pending if now - t.added_at > self.max_age_s]
            self._pending = [t for t in self._pending if t not in old]
        return old

    def seconds_to_next(self, now: float) -> float | None:
        """Time until the next pending target reaches the trigger line at the current speed."""
        speed = self.track.speed_counts_per_s() / self.counts_per_mm
        if speed <= 0 or self.track.latest() is None:
            return None
        count = self.track.count_at(now)
        with self._lock:
            gaps = [self.trigger_line_mm - self.predicted_xy(t, count)[0] for t in self._pending]
        if not gaps:
            return None
        return max(0.0, min(gaps) / speed)
