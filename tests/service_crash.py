"""Real crashes: ``gangue run`` as a child process, SIGKILLed at random moments of delivery and restarted.

The simulated PLC, the belt and the recognition feed live in this process (``tests/service_process.py``)
and survive every kill; the service keeps its delivery journal in its state directory and the spool
on disk, as on the sorter. The robot records every offer it sees, resends included (``Offer``), so the
verdict is the robot's, not the service's:

- every target the service owed the robot (handed to its PLC link, or finished ``done/`` in the spool)
  was taken by the robot (a receipt): ``lost`` counts those it never took;
- a target id the robot saw under two different seqs, or was taken twice, or two seqs carrying the same
  payload (the same capture of the same rock), is ``duplicated``; a seq offered again (the robot
  re-acknowledged it) is a ``resend``, allowed and counted (some kills come with a PLC power cycle,
  which resets the mailbox, so the journal's replays reach the robot again);
- every target written to the spool ends in ``done/`` or in ``failed/`` with a reason; none is left
  in the inbox or in ``claimed/``.

The seq -> target id map comes from the service's own log lines of every run (``target_id=X seq=N``:
written, rewritten, replayed from the journal, acknowledged); a seq the robot saw that no run named is
``unknown`` and counts as duplicated.

Kills are drawn from a seeded generator: the moment (during start-up and journal replay, within a few
ms of a mailbox write, or at a random uptime) and the uptime. The same seed gives the same schedule;
where each kill lands relative to the service's work depends on the CPU as well.

``make test`` runs a short version (``tests/test_service_crash.py``); the full one is a command::

    .venv/bin/python tests/service_crash.py --kills 50 --targets 200 --seed 1
"""

from __future__ import annotations

import argparse
import json
import random
import re
import sys
import tempfile
import threading
import time
from collections import Counter, defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

from service_process import GangueRun, Notifications, StaticSorter, free_port

from drivers.plc.register_map import DecodedTarget
from simulator.robot import Offer, Receipt

MODES = ("startup", "after_write", "uptime")
_SEQ_LINE = re.compile(r"drivers\.plc\.modbus: .*target_id=(\S+) seq=(\d+)")
_DROPPED = re.compile(r"dropped target_id=(\S+)")
_CYCLE_S = 1.5  # a first guess at one kill cycle (start-up plus uptime); the feed is paced after every kill


def _wait(cond: Callable[[], bool], timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.005)
    return False


class Feed:
    """The recognition system: one target every ``spacing_s``, whether the appliance is up or not. The
    spacing is set between kills (``pace``) so that the targets spread over the whole kill phase."""

    def __init__(self, sorter: StaticSorter, count: int, spacing_s: float) -> None:
        self.sorter, self.count, self.spacing_s = sorter, count, spacing_s
        self._thread = threading.Thread(target=self._run, name="crash-feed", daemon=True)

    def start(self) -> None:
        self._thread.start()

    @property
    def fed(self) -> int:
        return len(self.sorter.written)

    def pace(self, remaining_s: float) -> None:
        """Spread the targets not yet fed over ``remaining_s``."""
        self.spacing_s = min(2.0, max(0.05, remaining_s / max(1, self.count - self.fed)))

    def _run(self) -> None:
        for i in range(self.count):
            self.sorter.write_target(f"k{i:04d}")
            time.sleep(self.spacing_s)

    def join(self) -> None:
        self._thread.join()


def _kill_at_a_random_moment(run: GangueRun, notify: Notifications, ready_before: int, rng: random.Random) -> str:
    """Wait for the moment drawn for this run, SIGKILL it; returns the mode."""
    mode = rng.choices(MODES, weights=(1, 3, 2))[0]
    if mode == "startup":  # between spawn and READY: loading, journal replay, spool recovery
        time.sleep(rng.uniform(0.05, 1.2))
    else:
        _wait(lambda: len(notify.times("READY=1")) > ready_before, 60.0)
        if mode == "after_write":  # a few ms after a mailbox write: acknowledgement and journal in flux
            uptime = rng.uniform(0.3, 3.0)
            writes = sum("written target_id=" in line for line in list(run.log))
            _wait(lambda: sum("written target_id=" in line for line in list(run.log)) > writes, uptime)
            time.sleep(rng.uniform(0.0, 0.03))
        else:
            time.sleep(rng.uniform(0.2, 3.5))
    run.kill()  # SIGKILL: no drain, no journal compaction, no spool finish
    return mode


def run_crashes(
    root: Path,
    *,
    targets: int,
    kills: int,
    seed: int,
    ack_delay_s: float = 0.02,
    plc_power_cuts: float = 0.2,
    echo: Callable[[str], None] = lambda _: None,
) -> dict[str, Any]:
    """Feed ``targets`` recognition targets while SIGKILLing the service ``kills`` times; the summary.

    With probability ``plc_power_cuts`` a kill comes with a PLC power cycle (``SimulatedPlc.restart``:
    registers reset, the robot's memory of consumed seqs kept), so replayed targets reach the robot again
    as resends it must only re-acknowledge."""
    rng = random.Random(seed)
    sorter = StaticSorter.build(root / "sorter", seed=5)
    notify = Notifications(root / "notify.sock")
    sorter.plc.record_offers = True
    sorter.plc.ack_delay_s = ack_delay_s  # the robot's reaction time: a kill can land between write and ack
    config = sorter.config(free_port(), drain_timeout_s=20.0)
    runs: list[GangueRun] = []
    modes: Counter[str] = Counter()
    feed = Feed(sorter, targets, spacing_s=max(0.05, kills * _CYCLE_S / max(1, targets)))
    t0 = time.monotonic()
    plc_restarts = 0
    try:
        feed.start()
        for k in range(kills):
            runs.append(GangueRun(config, notify.path))
            modes[_kill_at_a_random_moment(runs[-1], notify, len(notify.times("READY=1")), rng)] += 1
            if rng.random() < plc_power_cuts:  # the same power dip takes the PLC: registers reset, memory kept
                sorter.plc.restart()
                plc_restarts += 1
            feed.pace((kills - k - 1) * (time.monotonic() - t0) / (k + 1))
            echo(f"kill {k + 1}/{kills}: rc {runs[-1].proc.returncode}, {feed.fed} targets fed")
        fed_while_killing = feed.fed
        feed.spacing_s = 0.3  # the rest, if any, to the last run
        ready_before = len(notify.times("READY=1"))
        runs.append(GangueRun(config, notify.path))
        feed.join()
        finished = _wait(lambda: len(notify.times("READY=1")) > ready_before, 60.0)
        finished = finished and _wait(lambda: _unfinished(sorter, runs) == set(), 120.0)
        rc = runs[-1].terminate(timeout_s=60.0)
        summary = _summarise(sorter, runs, kills, dict(modes))
        summary.update(elapsed_s=round(time.monotonic() - t0, 1), final_rc=rc, finished=finished, seed=seed)
        summary.update(plc_restarts=plc_restarts, fed_while_killing=fed_while_killing)
        summary["pass"] = bool(
            finished
            and rc == 0
            and summary["lost"] == 0
            and summary["duplicated"] == 0
            and not summary["seq_named_twice"]
            and not summary["unfinished"]
            and not summary["left_claimed"]
        )
        return summary
    finally:
        for r in runs:
            r.kill()
        notify.close()
        sorter.stop()


def _ids(directory: Path, suffix: str) -> set[str]:
    return {p.name.removesuffix(suffix) for p in directory.glob(f"*{suffix}")} if directory.is_dir() else set()


def _unfinished(sorter: StaticSorter, runs: list[GangueRun]) -> set[str]:
    """Targets not yet in done/ or failed/, and ids owed to the robot it has not taken yet."""
    spool = sorter.spool
    finished = _ids(spool / "done", ".json") | _ids(spool / "failed", ".reason")
    seqs = _seq_map(runs)[0]
    taken = {seqs.get(r.seq) for r in sorter.plc.receipts}
    owed = set(seqs.values()) | _ids(spool / "done", ".json")
    return (set(sorter.written) - finished) | (owed - taken - _dropped(runs))


def _seq_map(runs: list[GangueRun]) -> tuple[dict[int, str], list[str]]:
    """seq -> target id from every run's PLC-link log lines, and the seqs named for two ids (a fault)."""
    names: dict[int, set[str]] = defaultdict(set)
    for run in runs:
        for line in list(run.log):
            if m := _SEQ_LINE.search(line):
                names[int(m.group(2))].add(m.group(1))
    clashes = [f"seq {s}: {sorted(ids)}" for s, ids in names.items() if len(ids) > 1]
    return {s: min(ids) for s, ids in names.items()}, clashes


def _dropped(runs: list[GangueRun]) -> set[str]:
    return {m.group(1) for run in runs for line in list(run.log) if (m := _DROPPED.search(line))}


def _reason_kind(path: Path) -> str:
    """``not found: far_from_prediction`` of a .reason file, or the word before its first colon."""
    head = path.read_text(encoding="utf-8", errors="replace").split("\n", 1)[0]
    return head.split(" (", 1)[0] if head.startswith("not found:") else head.split(":", 1)[0]


def verdict(
    offers: list[Offer], receipts: list[Receipt], seq_to_id: dict[int, str], owed: set[str], dropped: set[str]
) -> dict[str, Any]:
    """Lost and duplicated, from what the robot saw (``offers``, resends included) and took (``receipts``)."""
    unknown = sorted({o.seq for o in offers if o.seq not in seq_to_id})
    seqs_by_id: dict[str, set[int]] = defaultdict(set)
    payloads: dict[int, set[DecodedTarget | None]] = defaultdict(set)
    for o in offers:
        if o.seq in seq_to_id:
            seqs_by_id[seq_to_id[o.seq]].add(o.seq)
        payloads[o.seq].add(o.target)
    taken = Counter(seq_to_id.get(r.seq, f"?{r.seq}") for r in receipts)
    two_seqs = {tid: sorted(seqs) for tid, seqs in seqs_by_id.items() if len(seqs) > 1}
    taken_twice = sorted(tid for tid, n in taken.items() if n > 1)
    by_payload: dict[DecodedTarget, set[int]] = defaultdict(set)
    for seq, ps in payloads.items():
        for payload in ps:
            if payload is not None:
                by_payload[payload].add(seq)
    one_payload = sorted(sorted(seqs) for seqs in by_payload.values() if len(seqs) > 1)
    lost = sorted(owed - set(taken) - dropped)
    return {
        "lost": len(lost),
        "lost_ids": lost,
        "duplicated": len(set(two_seqs) | set(taken_twice)) + len(one_payload) + len(unknown),
        "same_id_two_seqs": two_seqs,
        "taken_twice": taken_twice,
        "two_seqs_one_payload": one_payload,
        "seq_with_two_payloads": sorted(seq for seq, ps in payloads.items() if len(ps) > 1),
        "unknown_seqs": unknown,
        "taken_by_robot": len(taken),
        "offers_seen": len(offers),
        "resends": sum(1 for o in offers if o.taken is False),
    }


def _summarise(sorter: StaticSorter, runs: list[GangueRun], kills: int, modes: dict[str, int]) -> dict[str, Any]:
    spool = sorter.spool
    seq_to_id, clashes = _seq_map(runs)
    done = _ids(spool / "done", ".json")
    failed = _ids(spool / "failed", ".reason")
    dropped = _dropped(runs)
    owed = set(seq_to_id.values()) | done
    receipts = sorter.plc.receipts
    reasons = Counter(_reason_kind(spool / "failed" / f"{tid}.reason") for tid in failed)
    return {
        "kills": kills,
        "kill_modes": modes,
        "kill_rcs": sorted({r.proc.returncode for r in runs[:-1]}),
        "runs": len(runs),
        "targets": len(sorter.written),
        "owed": len(owed),
        **verdict(sorter.plc.offers, receipts, seq_to_id, owed, dropped),
        "redelivered": sorter.plc.redelivered,
        "replayed": sum("replaying target_id=" in line for r in runs for line in r.log),
        "seq_named_twice": clashes,
        "dropped": len(dropped),
        "done": len(done),
        "failed": len(failed),
        "failed_reasons": dict(reasons),
        "taken_then_failed": sorted({seq_to_id.get(r.seq) for r in receipts} & failed),
        "unfinished": sorted(set(sorter.written) - done - failed),
        "left_claimed": sorted(p.name for p in (spool / "claimed").glob("*")) if (spool / "claimed").is_dir() else [],
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("--kills", type=int, default=50)
    parser.add_argument("--targets", type=int, default=200)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--dir", type=Path, help="work directory (kept); a temporary one by default")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="gangue-crash-") as tmp:
        root = args.dir or Path(tmp)
        summary = run_crashes(
            root, targets=args.targets, kills=args.kills, seed=args.seed, echo=lambda s: print(s, file=sys.stderr)
        )
    print(json.dumps(summary, indent=1, sort_keys=True))
    return 0 if summary["pass"] else 1


if __name__ == "__main__":
    sys.exit(main())
