"""``gangue demo --soak DURATION``: the real service against an endless simulated belt, under faults.

Rows of two targets side by side (across the belt, 300 mm apart, each with its clutter) follow
each other every 330 mm; the belt runs at ``rate`` / 2 x 330 mm/s, so ``rate`` recognised targets
per second pass both cameras for ``duration_s``; new rocks are placed upstream as the belt moves (reused from a
pool, so generating them costs nothing) and rocks that left the belt are forgotten. Faults are
injected as in ``gangue demo --faults`` (``FaultInjector``). At the end the feed stops, the
pipeline drains, and the summary reports:

- ``lost``: located targets the PLC never received; ``duplicated``: targets it received twice
  (both must be 0). Corrupt recognition files are not targets: ``corrupt_injected`` /
  ``corrupt_moved_aside`` count them, and they are in the spool's ``failed/`` with a reason;
- ``acked_per_s``: targets acknowledged by the simulated robot per second of feed;
- ``p50_latency_ms`` / ``p99_latency_ms``: camera trigger -> data-valid written to the PLC;
- ``rss_mb_warm`` / ``rss_mb_end`` / ``rss_growth_pct``: resident memory of the whole process
  (appliance and simulator, sampled every 2 s): the median over the minute after the warm-up against
  the median over the last minute of the feed (a fifth of the run when shorter); ``rss_mb_max`` too;
- ``max_error_mm`` (and ``median_error_mm``, ``p95_error_mm``): grasp centre received by the PLC against
  the simulator's truth at the encoder count written with it;
- ``refused``: the targets that went to the spool's ``failed/``, counted by reason (``overload``,
  ``stale_encoder``, ``camera``, ``expired``, ``not_found:<locator reason>``, ...; the corrupt files as
  ``bad_input``);
- ``cpu_s_per_target``: the appliance's CPU seconds per recognised target, measured: the process's CPU
  from the service's start to its stop, minus the simulator threads' (``simulator/sim_cpu.py``); both
  cameras render in processes of their own (``simulator/camera_hardware.py``), as real cameras do in
  their own hardware, so the appliance's threads do no rendering. ``cpu_s_per_located``: the same CPU
  over the located targets; ``cpu_s_simulator`` and ``cpu_s_cameras`` are the rest;
- ``pass``: lost = 0, duplicated = 0, max_error_mm <= 5, acked_per_s >= ``min_rate`` (default: 95 % of a
  feed of up to 10 targets a second, 9 a second from a faster feed: what a sorter line needs, the rest may
  be refused) and RSS growth <= 5 % (10 % from a feed above 10 a second, where most targets are refused).

Only the per-target outcome is kept (a bit mask, not every event), so the soak's own bookkeeping
does not grow like a leak would.
"""

from __future__ import annotations

import logging
import re
import statistics
import threading
import time
from array import array
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from appliance.base.errors import GangueError
from appliance.service.pipeline import TargetEvent
from simulator import sim_cpu
from simulator.belt import BeltProfile
from simulator.demo import (
    GROUP_SPACING_MM,
    RECOGNITION_OFFSET_MM,
    SimulatedSorter,
    cpu_summary,
    parse_faults,
    plc_role_of,
    refusal_kind,
    set_up_sorter,
)
from simulator.recognition import SimRecognitionSystem
from simulator.robot import Receipt
from simulator.world import SimRock

log = logging.getLogger("simulator.soak")

KIND_BITS = {k: 1 << i for i, k in enumerate(("claimed", "located", "not_found", "failed", "written", "acked",
                                                "dropped"))}  # fmt: skip
TERMINAL_MASK = KIND_BITS["acked"] | KIND_BITS["failed"] | KIND_BITS["not_found"] | KIND_BITS["dropped"]
ROCK_POOL = 40
# The simulated sorting camera's process renders on this machine's cores, beside the appliance: 960 x 720
# at 0.75 mm/px, the same field of view as the demo's 1440 x 1080 at 0.5 mm/px, at less than half the
# rendering cost.
SOAK_SORTING_SIZE = (960, 720)
SOAK_SORTING_MM_PER_PX = 0.75
ROW_V_MM = (-150.0, 150.0)  # each row: two targets side by side across the belt
LEAD_MM = 2500.0  # rocks are placed this far upstream of the recognition line
FORGET_BEYOND_MM = 8000.0  # rocks past this world x are forgotten (far enough for a frame rendered late)
MAX_RSS_GROWTH_PCT = 5.0
MAX_RSS_GROWTH_PCT_OVERFED = 10.0  # a feed above LINE_RATE: refusing most targets churns more memory
MAX_ERROR_MM = 5.0  # the robot's grasp tolerance: a grasp further off is a wrong grasp
LINE_RATE = 10.0  # targets per second one appliance must keep up with
OVERFED_MIN_RATE = 9.0  # delivered when fed faster than LINE_RATE
START_S = 2.0


def parse_duration(text: str) -> float:
    """``600``, ``90s``, ``10m``, ``1h`` -> seconds."""
    m = re.fullmatch(r"\s*(\d+(?:\.\d+)?)\s*([smh]?)\s*", text)
    if not m:
        raise GangueError(f"--soak: expected a duration like 600, 90s, 10m or 1h, got {text!r}")
    return float(m.group(1)) * {"": 1, "s": 1, "m": 60, "h": 3600}[m.group(2)]


def rss_mb() -> float:
    with open("/proc/self/status", encoding="ascii") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


class Tally:
    """Per-target outcome as a bit mask, plus the few numbers the summary needs."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.mask: dict[str, int] = {}
        self.seq_to_id: dict[int, str] = {}
        self.latency_ms = array("f")
        self.match_ms = array("f")
        self.stage_ms: dict[str, float] = {}  # sums over located targets of each locator stage's time
        self.refused: dict[str, str] = {}  # target id -> why it went to failed/ (refused targets only)
        self.acked_twice = 0
        self.replayed = 0

    def __call__(self, ev: TargetEvent) -> None:
        with self.lock:
            bit = KIND_BITS.get(ev.kind)
            if bit is None:
                return
            old = self.mask.get(ev.target_id, 0)
            if ev.kind == "acked" and old & bit:
                self.acked_twice += 1
            self.mask[ev.target_id] = old | bit
            if ev.kind == "written":
                self.seq_to_id[int(ev.data["seq"])] = ev.target_id
                if "latency_ms" in ev.data:
                    self.latency_ms.append(float(ev.data["latency_ms"]))
                if ev.data.get("replayed"):
                    self.replayed += 1
            elif ev.kind == "located":
                timings = ev.data.get("timings_ms", {})
                self.match_ms.append(float(timings.get("total", 0.0)))
                for k, v in timings.items():
                    self.stage_ms[k] = self.stage_ms.get(k, 0.0) + float(v)
            elif ev.kind in ("failed", "not_found"):
                self.refused[ev.target_id] = refusal_kind(ev.kind, str(ev.data.get("reason", "")))

    def count(self, kind: str, ids: set[str]) -> int:
        bit = KIND_BITS[kind]
        with self.lock:
            return sum(1 for tid in ids if self.mask.get(tid, 0) & bit)

    def terminal(self, ids: list[str]) -> int:
        with self.lock:
            return sum(1 for tid in ids if self.mask.get(tid, 0) & TERMINAL_MASK)


def _pct(values: array[float], q: float) -> float | None:
    return round(float(np.percentile(np.asarray(values), q)), 2) if len(values) else None


def run_soak(
    duration_s: float,
    rate: float = 11.0,
    seed: int = 1,
    state_dir: Path | None = None,
    quiet: bool = False,
    log_level: str = "WARNING",
    locator: str | None = None,
    faults: str | None = None,
    fault_interval_s: float = 4.0,
    warmup_s: float | None = None,
    min_rate: float | None = None,
    settings: dict[str, Any] | None = None,
) -> dict[str, Any]:
    fault_names = parse_faults(faults)
    logging.getLogger().setLevel(log_level)
    warmup_s = min(60.0, duration_s / 5) if warmup_s is None else warmup_s
    profile = BeltProfile(speed_mm_s=rate / len(ROW_V_MM) * GROUP_SPACING_MM)
    sorter = SimulatedSorter.build(
        seed,
        t0=time.monotonic() + 1.5,
        profile=profile,
        rock_pool=ROCK_POOL,
        sorting_size=SOAK_SORTING_SIZE,
        sorting_mm_per_px=SOAK_SORTING_MM_PER_PX,
        plc_role=plc_role_of(settings),
    )
    sorter.wait_ready()
    sorter.belt.t0 = time.monotonic() + 1.5  # the belt's clock starts once both cameras serve
    world = sorter.world
    tally = Tally()
    setup = set_up_sorter(
        sorter, state_dir, seed, log_level, locator, fault_names, fault_interval_s, settings, tally, "gangue-soak-"
    )
    run, injector, corrupt = setup.run, setup.run.injector, setup.run.corrupt
    recognition = SimRecognitionSystem(
        world, sorter.recognition_hw, setup.config.spool.directory, [], seed, endless=True
    )

    # The endless belt: groups placed ahead of the recognition line, forgotten once past the robot.
    stop_feed = threading.Event()
    next_u = [0.0]  # belt coordinate of the next row, set when the feed starts
    n_targets = [0]

    def feed() -> None:
        while not stop_feed.is_set():
            travel = world.belt.position_mm(time.monotonic())
            new, placed = [], []
            while next_u[0] + travel > -RECOGNITION_OFFSET_MM - LEAD_MM:
                row: list[SimRock] = []
                for v in ROW_V_MM:  # targets side by side across the belt
                    jitter = float(world.rng.uniform(-20, 20))
                    new.append(world.add_group(next_u[0], f"s{n_targets[0]:06d}", v + jitter, beside=row))
                    row += world.last_group
                    n_targets[0] += 1
                placed += row
                next_u[0] -= GROUP_SPACING_MM
            if new:
                sorter.announce(placed)
                recognition.add(new)
            world.forget_passed(travel, FORGET_BEYOND_MM)
            stop_feed.wait(0.05)

    rss: list[tuple[float, float]] = []
    stop_rss = threading.Event()
    received: Counter[str] = Counter()
    errors = array("f")
    unknown = [0]

    waiting: list[tuple[int, Receipt]] = []  # receipts whose "written" event was not seen yet

    def consume_receipts(final: bool = False) -> None:
        """What the robot received, checked against the truth and then forgotten (no growth). The robot
        can latch a target before the appliance's "written" event is delivered: such a receipt waits
        for up to 3 rounds before it counts as unknown (a duplicate)."""
        batch = waiting[:] + [(0, r) for r in sorter.plc.take_receipts()]
        waiting.clear()
        for tries, r in batch:
            with tally.lock:
                tid = tally.seq_to_id.pop(r.seq, None)
            if tid is None:  # not written yet, received before (twice), or never written
                if tries < 3 and not final:
                    waiting.append((tries + 1, r))
                else:
                    unknown[0] += 1
                continue
            received[tid] += 1
            if tid in world.targets:
                truth = world.truth(tid, r.target.encoder_count, r.host_time)
                del world.targets[tid]
                errors.append(float(np.hypot(r.target.x_mm - truth.x_mm, r.target.y_mm - truth.y_mm)))

    def sample_rss() -> None:
        while not stop_rss.wait(2.0):
            consume_receipts()
            rss.append((time.monotonic() - t_start, rss_mb()))

    feeder = sim_cpu.thread(feed, "soak-feed")
    sampler = sim_cpu.thread(sample_rss, "soak-rss")
    bar = tqdm(total=int(duration_s), desc="soak", unit="s", disable=quiet, leave=False)
    t_start = time.monotonic()
    cpu = sim_cpu.ApplianceCpu()
    try:
        run.service.start()
        cpu.start()
        cameras0 = sorter.camera_cpu_s()
        # The first row reaches the recognition line START_S after the feed starts, wherever the belt has got
        # to while the service started: no rock is recognised already past the sorting camera.
        next_u[0] = (
            -RECOGNITION_OFFSET_MM - 150.0 - world.belt.position_mm(time.monotonic()) - START_S * profile.speed_mm_s
        )
        feeder.start()
        recognition.start()
        sampler.start()
        injector.start()
        while time.monotonic() - t_start < duration_s:
            time.sleep(1.0)
            bar.n = min(int(time.monotonic() - t_start), int(duration_s))
            bar.set_postfix(acked=sum(1 for m in list(tally.mask.values()) if m & KIND_BITS["acked"]), refresh=True)
        t_feed_end = time.monotonic()
        feed_s = t_feed_end - t_start
        # Rates over the time targets actually arrived (from the first recognition to the end of the feed).
        rate_s = t_feed_end - (recognition.first_at or t_start)
        stop_feed.set()
        injector.stop()
        recognition.stop()  # rocks planned and not yet on the recognition line are never recognised
        recognised = list(recognition.recognised)
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline and (
            tally.terminal(recognised) < len(recognised) or corrupt.moved_aside() < len(corrupt.ids)
        ):
            time.sleep(0.1)
        stop_rss.set()
        cpu.main_done()
        faults_left = run.finish(drain_timeout_s=5.0)
        cpu.stop()
        cameras1 = sorter.camera_cpu_s()
        final_counters = dict(run.service.counters)
        stage_ms = run.service.stage_means_ms()
    finally:
        stop_feed.set()
        stop_rss.set()
        injector.stop()
        recognition.stop()
        sorter.plc.stop()
        sorter.stop_cameras()
        bar.close()

    consume_receipts()
    consume_receipts(final=True)
    ids = set(recognised)
    located = {tid for tid in ids if tally.mask.get(tid, 0) & KIND_BITS["located"]}
    acked = tally.count("acked", ids)
    # Medians over a window (a minute, or a fifth of a short run): a burst of queued frames during a fault
    # is not growth, a creep is.
    win = min(60.0, max(4.0, feed_s / 5))
    warm = [mb for t, mb in rss if warmup_s <= t < warmup_s + win]
    end = [mb for t, mb in rss if feed_s - win <= t < feed_s]
    rss_warm = statistics.median(warm) if warm else float("nan")
    rss_end = statistics.median(end) if end else float("nan")
    growth = (rss_end - rss_warm) / rss_warm * 100.0 if warm and end else float("nan")
    summary: dict[str, Any] = {
        "mode": "soak",
        "locator": run.service.locator.backend_name,
        "settings": settings or {},
        "duration_s": round(feed_s, 1),
        "rate_target_per_s": rate,
        "belt_speed_mm_s": round(profile.speed_mm_s, 1),
        "sorting_camera": f"{SOAK_SORTING_SIZE[0]}x{SOAK_SORTING_SIZE[1]} at {SOAK_SORTING_MM_PER_PX} mm/px",
        "targets": len(ids),
        "claimed": tally.count("claimed", ids),
        "located": len(located),
        "not_found": tally.count("not_found", ids),
        "failed": tally.count("failed", ids),
        "refused": dict(Counter(tally.refused.values())),
        "written": tally.count("written", ids),
        "acked": acked,
        "received_by_plc": len(received),
        "lost": len([tid for tid in located if received[tid] == 0]),
        "duplicated": sum(1 for n in received.values() if n > 1) + unknown[0],
        "acked_twice": tally.acked_twice,
        "dropped": tally.count("dropped", ids),
        "replayed_from_journal": tally.replayed,
        "acked_per_s": round(acked / rate_s, 2),
        "recognised_per_s": round(len(ids) / rate_s, 2),
        "p50_latency_ms": _pct(tally.latency_ms, 50),
        "p99_latency_ms": _pct(tally.latency_ms, 99),
        "p50_match_ms": _pct(tally.match_ms, 50),
        "p99_match_ms": _pct(tally.match_ms, 99),
        "match_stage_mean_ms": {k: round(v / len(tally.match_ms), 2) for k, v in sorted(tally.stage_ms.items())},
        "median_error_mm": _pct(errors, 50),
        "p95_error_mm": _pct(errors, 95),
        "max_error_mm": round(float(max(errors)), 2) if errors else None,
        "warmup_s": warmup_s,
        "rss_mb_warm": round(rss_warm, 1),
        "rss_mb_end": round(rss_end, 1),
        "rss_mb_max": round(max((mb for t, mb in rss if t >= warmup_s), default=float("nan")), 1),
        "rss_growth_pct": round(growth, 2),
        # (seconds, MB) about every duration/10, to tell a trend from a step
        "rss_timeline": [[round(t), round(mb, 1)] for t, mb in rss[:: max(1, len(rss) // 10)]],
        "service_counters_last_run": final_counters,
        "stage_mean_ms_last_run": stage_ms,
    }
    summary.update(cpu_summary(cpu, len(ids), len(located), cameras0, cameras1))
    summary.update(run.summary(faults_left))
    overfed = rate > LINE_RATE
    if min_rate is None:
        min_rate = OVERFED_MIN_RATE if overfed else 0.95 * rate
    summary["min_rate"] = round(min_rate, 2)
    summary["pass"] = bool(
        summary["lost"] == 0
        and summary["duplicated"] == 0
        and (summary["max_error_mm"] or 0.0) <= MAX_ERROR_MM
        and summary["acked_per_s"] >= min_rate
        and growth <= (MAX_RSS_GROWTH_PCT_OVERFED if overfed else MAX_RSS_GROWTH_PCT)
        and (not corrupt.ids or summary["corrupt_moved_aside"] == len(corrupt.ids))
    )
    setup.cleanup()
    return summary
