"""appliance.tracker: counter wrap, unwrapped history, speed, belt state and trigger timing."""

from __future__ import annotations

import numpy as np
import pytest

from appliance.base.counter import wrap_delta
from appliance.spool import RecognitionTarget
from appliance.tracker import EncoderTrack, Tracker
from drivers.encoder.base import EncoderSample

M32 = 1 << 32
DT = 0.005  # 200 Hz polling
SPEED = 8000  # counts/s
STEP = 40  # counts per sample at SPEED and DT


def target(tid: str = "t1", count: int = 0, xy: tuple[float, float] = (1400.0, 30.0)) -> RecognitionTarget:
    return RecognitionTarget(
        target_id=tid,
        class_name="gangue",
        class_code=1,
        encoder_count=count,
        belt_xy_mm=xy,
        polygon=np.array([[10, 10], [40, 10], [40, 30], [10, 30]], np.float32),
        image=np.zeros((48, 64, 3), np.uint8),
        claimed_at=0.0,
    )


def feed(track: EncoderTrack, start_raw: int, n: int, *, t0: float = 0.0, step: int = STEP) -> None:
    for i in range(n):
        track.add(EncoderSample(t0 + i * DT, (start_raw + i * step) % track.modulus))


# -- wrap_delta --------------------------------------------------------------------------------


def test_wrap_delta_forward_and_backward_across_the_32_bit_wrap() -> None:
    assert wrap_delta(5, M32 - 5) == 10
    assert wrap_delta(M32 - 5, 5) == -10
    assert wrap_delta(0, M32 - 1) == 1
    assert wrap_delta(M32 - 1, 0) == -1
    assert wrap_delta(123, 123) == 0
    assert wrap_delta(1000, 400) == 600
    assert wrap_delta(400, 1000) == -600


def test_wrap_delta_half_range() -> None:
    assert wrap_delta(M32 // 2 - 1, 0) == M32 // 2 - 1
    assert wrap_delta(M32 // 2, 0) == -(M32 // 2)  # ambiguous: taken as backwards
    assert wrap_delta(0, M32 // 2 + 1) == M32 // 2 - 1


@pytest.mark.parametrize("bits", [8, 16, 24, 31, 48, 64])
def test_wrap_delta_other_widths(bits: int) -> None:
    mod = 1 << bits
    assert wrap_delta(3, mod - 6, bits) == 9
    assert wrap_delta(mod - 6, 3, bits) == -9
    assert wrap_delta(mod // 4, 0, bits) == mod // 4
    assert wrap_delta(0, mod // 4, bits) == -(mod // 4)


def test_wrap_delta_8_bit_examples() -> None:
    assert wrap_delta(250, 5, 8) == -11
    assert wrap_delta(5, 250, 8) == 11
    assert wrap_delta(127, 0, 8) == 127
    assert wrap_delta(128, 0, 8) == -128


# -- EncoderTrack ------------------------------------------------------------------------------


@pytest.mark.parametrize("start_raw", [1000, M32 - 3000, M32 - 1])
def test_unwrapped_count_is_continuous_across_the_wrap(start_raw: int) -> None:
    track = EncoderTrack(bits=32, history_s=10.0)
    feed(track, start_raw, 201)  # 1 s at 8000 counts/s
    t_last, c_last = track.latest()  # type: ignore[misc]
    assert t_last == pytest.approx(1.0)
    assert c_last == start_raw + 200 * STEP  # not wrapped: 8000 counts after the start
    assert track.wrap(c_last) == (start_raw + 8000) % M32
    assert track.speed_counts_per_s() == pytest.approx(SPEED, rel=1e-9)


def test_unwrap_of_a_raw_count_near_the_latest() -> None:
    track = EncoderTrack(bits=32)
    with pytest.raises(LookupError):
        track.unwrap(5)
    feed(track, M32 - 3000, 201)  # latest raw is 5000 after the wrap
    _, latest = track.latest()  # type: ignore[misc]
    assert track.unwrap(M32 - 400) == latest - 5400  # recognised before the wrap
    assert track.unwrap(4000) == latest - 1000
    assert track.unwrap(6000) == latest + 1000


def test_unwrapping_with_a_16_bit_counter() -> None:
    track = EncoderTrack(bits=16)
    feed(track, 65000, 101, step=100)  # 10 000 counts: wraps 65536 once
    assert track.latest()[1] == 65000 + 10000  # type: ignore[index]
    assert track.speed_counts_per_s() == pytest.approx(100 / DT)
    with pytest.raises(ValueError):
        track.add(EncoderSample(99.0, 1 << 16))
    with pytest.raises(ValueError):
        track.add(EncoderSample(99.0, -1))


def test_speed_follows_a_ramp_within_the_window() -> None:
    # Acceleration 4000 counts/s²: c(t) = 4000 t + 2000 t², v(t) = 4000 + 4000 t.
    track = EncoderTrack(bits=32, speed_window_s=0.5)
    start = M32 - 5000
    for i in range(401):
        t = i * DT
        track.add(EncoderSample(t, (start + round(4000 * t + 2000 * t * t)) % M32))
    # The least-squares slope over a window equals the speed at the middle of the window.
    assert track.speed_counts_per_s() == pytest.approx(4000 + 4000 * 1.75, rel=2e-3)
    assert track.speed_counts_per_s(at=1.0) == pytest.approx(4000 + 4000 * 0.75, rel=2e-3)
    assert track.speed_counts_per_s(at=0.6) == pytest.approx(4000 + 4000 * 0.35, rel=2e-3)
    # Positions between samples are interpolated, not estimated from the speed.
    t = 1.2345
    assert track.count_at(t) - start == pytest.approx(4000 * t + 2000 * t * t, abs=2.0)


def test_count_at_interpolates_and_extrapolates() -> None:
    track = EncoderTrack(bits=32)
    with pytest.raises(LookupError):
        track.count_at(0.0)
    start = M32 - 2000
    feed(track, start, 201, t0=10.0)
    assert track.count_at(10.0) == start
    assert track.count_at(10.5) == pytest.approx(start + 4000)
    assert track.count_at(10.5025) == pytest.approx(start + 4020)  # between two samples
    assert track.count_at(10.0013) == pytest.approx(start + 10.4)
    assert track.count_at(11.0) == start + 8000
    assert track.count_at(11.1) == pytest.approx(start + 8800)  # beyond the last sample
    assert track.count_at(9.9) == pytest.approx(start - 800)  # before the first
    assert track.has_sample_after(11.0) and not track.has_sample_after(11.0001)


def test_count_at_with_a_single_sample() -> None:
    track = EncoderTrack(bits=32)
    track.add(EncoderSample(1.0, 777))
    assert track.count_at(1.0) == 777
    assert track.count_at(2.0) == 777  # no speed from one sample
    assert track.speed_counts_per_s() == 0.0


def test_history_is_trimmed_and_old_times_are_extrapolated() -> None:
    track = EncoderTrack(bits=32, history_s=1.0)
    feed(track, 0, 601)  # 3 s
    assert track.count_at(0.5) == pytest.approx(0.5 * SPEED)
    assert track.count_at(2.5) == pytest.approx(2.5 * SPEED)


def test_out_of_order_and_duplicate_samples_are_ignored() -> None:
    track = EncoderTrack(bits=32)
    feed(track, 100, 11)  # up to t=0.05, count 500
    before = track.latest()
    track.add(EncoderSample(0.02, 999_999))  # older
    track.add(EncoderSample(0.05, 999_999))  # same time as the latest
    assert track.latest() == before
    assert track.count_at(0.02) == 100 + 4 * STEP
    assert track.speed_counts_per_s() == pytest.approx(SPEED)
    track.add(EncoderSample(0.055, 540))
    assert track.latest() == (0.055, 540)


def test_state() -> None:
    track = EncoderTrack(bits=32, speed_window_s=0.5)
    assert track.state(now=0.0, stale_s=0.5, stopped_below_counts_s=20) == "no_data"
    feed(track, M32 - 100, 101)  # running at 8000 counts/s until t=0.5
    assert track.state(now=0.5, stale_s=0.5, stopped_below_counts_s=20) == "running"
    assert track.state(now=0.99, stale_s=0.5, stopped_below_counts_s=20) == "running"
    assert track.state(now=1.01, stale_s=0.5, stopped_below_counts_s=20) == "stale"
    # The belt stops: fresh samples, constant count.
    last = track.latest()[1] % M32  # type: ignore[index]
    for i in range(1, 121):
        track.add(EncoderSample(0.5 + i * DT, last))
    assert track.state(now=1.1, stale_s=0.5, stopped_below_counts_s=20) == "stopped"
    assert track.state(now=5.0, stale_s=0.5, stopped_below_counts_s=20) == "stale"  # dead link, not a stop
    # A slow creep below the threshold is still "stopped"; above it is "running".
    for i in range(1, 101):
        track.add(EncoderSample(1.1 + i * DT, last + i // 20))  # 10 counts/s
    assert track.speed_counts_per_s() == pytest.approx(10, rel=0.2)
    assert track.state(now=1.6, stale_s=0.5, stopped_below_counts_s=20) == "stopped"
    assert track.state(now=1.6, stale_s=0.5, stopped_below_counts_s=5) == "running"


# -- Tracker -----------------------------------------------------------------------------------


def make_tracker(track: EncoderTrack) -> Tracker:
    return Tracker(track, counts_per_mm=10.0, recognition_offset_mm=1500.0, trigger_line_mm=0.0, max_age_s=120.0)


def test_predicted_xy_uses_offset_and_counts_per_mm() -> None:
    track = EncoderTrack(bits=32)
    feed(track, 5000, 2)
    tracker = Tracker(track, counts_per_mm=12.5, recognition_offset_mm=1450.0, trigger_line_mm=0.0, max_age_s=9)
    tracked = tracker.add(target(count=5000, xy=(1400.0, -35.0)), now=0.0)
    assert tracked.recognition_count == 5000
    assert tracker.predicted_xy(tracked, 5000) == (pytest.approx(-50.0), -35.0)
    assert tracker.predicted_xy(tracked, 5000 + 1250) == (pytest.approx(50.0), -35.0)
    assert tracker.predicted_xy(tracked, 5000 - 125) == (pytest.approx(-60.0), -35.0)


def test_add_needs_an_encoder_sample() -> None:
    tracker = make_tracker(EncoderTrack(bits=32))
    with pytest.raises(LookupError):
        tracker.add(target(), now=0.0)
    assert tracker.take_due(0.0) == []
    assert tracker.seconds_to_next(0.0) is None


@pytest.mark.parametrize("start_raw", [1000, M32 - 2000, M32 - 1600])
def test_take_due_releases_exactly_at_the_trigger_line(start_raw: int) -> None:
    """Recognised at sample 40 (t=0.2), 100 mm before the line: due at sample 65 (t=0.325).

    With start_raw = 2**32 - 2000 the recognition count is 2**32 - 400 and the counter has wrapped
    to a small number by the time the target is added and released.
    """
    track = EncoderTrack(bits=32)
    tracker = make_tracker(track)
    rec_raw = (start_raw + 40 * STEP) % M32
    released_at = None
    for i in range(120):
        t = i * DT
        track.add(EncoderSample(t, (start_raw + i * STEP) % M32))
        if i == 50:  # the recognition pair was claimed a little after the recognition
            tracked = tracker.add(target(count=rec_raw), now=t)
            assert tracked.recognition_count == start_raw + 40 * STEP
            assert tracker.predicted_xy(tracked, track.count_at(t)) == (pytest.approx(-100 + 40.0), 30.0)
        due = tracker.take_due(now=t)
        if due:
            assert released_at is None, "released twice"
            assert [d.target.target_id for d in due] == ["t1"]
            assert tracker.predicted_xy(due[0], track.count_at(t))[0] == pytest.approx(0.0)
            released_at = i
    assert released_at == 65
    assert tracker.pending() == []
    if start_raw == M32 - 2000:
        assert rec_raw == M32 - 400
        assert (start_raw + 65 * STEP) % M32 == 600


def test_take_due_between_samples_uses_interpolation() -> None:
    track = EncoderTrack(bits=32)
    tracker = make_tracker(track)
    feed(track, M32 - 1000, 101)  # to t=0.5
    tracker.add(target(count=M32 - 1000), now=0.5)  # recognised at t=0: due at t=0.125
    # Query times before the last sample: the count there is interpolated from the history.
    assert tracker.take_due(now=0.1249) == []
    assert [d.target.target_id for d in tracker.take_due(now=0.1251)] == ["t1"]


def test_take_due_extrapolates_past_the_last_sample() -> None:
    track = EncoderTrack(bits=32)
    tracker = make_tracker(track)
    feed(track, M32 - 1000, 21)  # to t=0.1
    tracker.add(target(count=M32 - 1000), now=0.1)
    assert tracker.take_due(now=0.124) == []
    assert len(tracker.take_due(now=0.126)) == 1


def test_take_due_keeps_the_targets_not_yet_due() -> None:
    track = EncoderTrack(bits=32)
    tracker = make_tracker(track)
    feed(track, 0, 41)  # to t=0.2, count 1600
    near = tracker.add(target("near", count=1600, xy=(1500.0, 0.0)), now=0.2)  # on the line already
    far = tracker.add(target("far", count=1600, xy=(1300.0, 0.0)), now=0.2)  # 200 mm to go
    assert tracker.take_due(now=0.2) == [near]
    assert tracker.pending() == [far]
    assert tracker.take_due(now=0.2) == []


def test_identical_targets_are_released_without_comparing_arrays() -> None:
    """The same recognition sent twice: two pending entries with equal fields (numpy arrays inside)."""
    track = EncoderTrack(bits=32)
    tracker = make_tracker(track)
    feed(track, 0, 41)
    first = tracker.add(target("dup", count=0, xy=(1500.0, 0.0)), now=0.2)
    second = tracker.add(target("dup", count=0, xy=(1500.0, 0.0)), now=0.2)
    later = tracker.add(target("dup", count=1600, xy=(1400.0, 0.0)), now=0.2)
    due = tracker.take_due(now=0.2)
    assert len(due) == 2 and due[0] is first and due[1] is second
    assert tracker.pending() == [later]
    assert tracker.take_expired(now=500.0) == [later]


def test_take_expired() -> None:
    track = EncoderTrack(bits=32)
    tracker = make_tracker(track)
    feed(track, 0, 2)
    old = tracker.add(target("old", count=0, xy=(0.0, 0.0)), now=10.0)
    young = tracker.add(target("young", count=0, xy=(0.0, 0.0)), now=60.0)
    assert tracker.take_expired(now=130.0) == []  # exactly max_age: not yet
    assert tracker.take_expired(now=130.01) == [old]
    assert tracker.pending() == [young]
    assert tracker.take_expired(now=181.0) == [young]
    assert tracker.pending() == []


def test_seconds_to_next() -> None:
    track = EncoderTrack(bits=32)
    tracker = make_tracker(track)
    feed(track, M32 - 800, 21)  # 800 mm/s, to t=0.1 (count 2**32)
    assert tracker.seconds_to_next(0.1) is None  # nothing pending
    tracker.add(target("a", count=0, xy=(1300.0, 0.0)), now=0.1)  # 200 mm to go
    tracker.add(target("b", count=0, xy=(1420.0, 0.0)), now=0.1)  # 80 mm to go
    assert tracker.seconds_to_next(0.1) == pytest.approx(0.1)
    assert tracker.seconds_to_next(0.15) == pytest.approx(0.05)  # extrapolated travel
    assert tracker.seconds_to_next(0.3) == 0.0  # overdue
    tracker.take_due(0.3)
    assert [t.target.target_id for t in tracker.pending()] == ["a"]
    assert tracker.seconds_to_next(0.3) == pytest.approx(0.05)


def test_seconds_to_next_is_none_on_a_stopped_belt() -> None:
    track = EncoderTrack(bits=32)
    tracker = make_tracker(track)
    for i in range(50):
        track.add(EncoderSample(i * DT, 4242))
    tracker.add(target(count=4242, xy=(1300.0, 0.0)), now=0.25)
    assert tracker.seconds_to_next(0.25) is None
    assert tracker.take_due(10.0) == []


def test_count_between_samples_only_interpolates_between_close_samples() -> None:
    track = EncoderTrack(bits=32, history_s=1.0)
    start = M32 - 2000
    feed(track, start, 201, t0=10.0)  # 10.0 .. 11.0 s, every 5 ms, 8000 counts/s
    assert track.count_between_samples(10.5025, 0.01) == pytest.approx(start + 4020)
    assert track.count_between_samples(10.5, 0.01) == start + 4000  # on a sample
    assert track.count_between_samples(10.5025, 0.004) is None  # the samples around it are 5 ms apart
    assert track.count_between_samples(11.001, 1.0) is None  # no sample after it yet: never extrapolated
    track.add(EncoderSample(11.5, (start + 12000) % M32))  # 0.5 s without a sample, then one
    assert track.count_between_samples(11.2, 0.1) is None  # the gap around 11.2 s is too wide to trust
    assert track.count_between_samples(11.2, 1.0) == pytest.approx(start + 8000 + 0.4 * 4000)
    assert track.count_between_samples(10.2, 0.01) is None  # older than the history: not known any more


def test_count_between_samples_skips_samples_whose_timestamp_is_too_uncertain_for_the_belt_speed() -> None:
    track = EncoderTrack(bits=32, history_s=1.0)
    for i in range(201):  # 10.0 .. 11.0 s, every 5 ms, 8000 counts/s; two slow polls around 10.5025 s
        track.add(EncoderSample(10.0 + i * 0.005, 1000 + 40 * i, uncertainty_s=0.002 if i in (100, 101) else 0.0001))
    # 2 ms at 8000 counts/s is 16 counts of travel: too uncertain for a 10-count bound, so the certain
    # samples 5 ms further out bracket the exposure instead.
    assert track.count_between_samples(10.5025, 0.02, max_error_counts=10) == pytest.approx(1000 + 4020)
    assert track.count_between_samples(10.5025, 0.012, max_error_counts=10) is None  # 15 ms apart: too sparse
    assert track.count_between_samples(10.5025, 0.012, max_error_counts=20) == pytest.approx(1000 + 4020)
    # A stopped belt makes any timestamp certain in travel.
    track.add(EncoderSample(11.1, 1000 + 8000, uncertainty_s=0.002))
    track.add(EncoderSample(11.2, 1000 + 8000, uncertainty_s=0.002))
    assert track.count_between_samples(11.15, 0.1, max_error_counts=1) == 1000 + 8000


def test_a_burst_of_uncertain_samples_does_not_lock_out_later_ones() -> None:
    track = EncoderTrack(bits=32, history_s=5.0)
    t = 0.0
    for i in range(400):  # 2 s at 8000 counts/s, the middle second polled slowly
        slow = 100 <= i < 300
        track.add(EncoderSample(t, 40 * i, uncertainty_s=0.002 if slow else 0.0001))
        t += 0.005
    assert track.count_between_samples(1.0025, 0.02, max_error_counts=10) is None
    assert track.count_between_samples(1.8025, 0.02, max_error_counts=10) == pytest.approx(40 * 360.5)
