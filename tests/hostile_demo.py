"""A running ``gangue demo`` fed hostile spool files (tests/test_spool_hostile_demo.py, tools/spool_hostile_demo.py).

The demo runs as its own process (the real ``gangue demo`` command, through ``appliance.cli.main``) so that
its peak RSS (``ru_maxrss`` of that process alone, not of the camera processes it starts) is its own. The
hostile pairs are made before it starts, each in a directory of its own beside the spool, and dropped as
the recognition system would drop a pair, by renames: every image first, then every JSON. They go in two
waves once the demo's first target is done: the hostile kinds, then a burst of junk pairs.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from spool_hostile_cases import CASES, LIVE_CASES, Case, good_png, junk_cases

REPO = Path(__file__).resolve().parents[1]
# ``gangue demo`` as the console script runs it, and then its own peak RSS (kB on Linux) on a line of its own.
RUNNER = (
    "import json, resource, sys\n"
    "from appliance.cli import main\n"
    "rc = main(sys.argv[1:])\n"
    "print(json.dumps({'ru_maxrss_kb': resource.getrusage(resource.RUSAGE_SELF).ru_maxrss}), flush=True)\n"
    "sys.exit(rc)\n"
)
FIRST_TARGET_S = 180.0  # the demo's start-up (camera processes, models) and its first target, at the most
WAVE_GAP_S = 1.0  # between the hostile kinds and the junk burst
JUNK_PAIRS = 200
SUBDIRS = {"claimed", "done", "failed"}


@dataclass(frozen=True)
class Dropped:
    """One hostile pair: its case, where it must end in failed/ and the words its reason must hold."""

    case: str
    failed_as: str
    expected: str


@dataclass(frozen=True)
class Staged:
    directory: Path  # where the case made its files
    dropped: Dropped


@dataclass
class DemoRun:
    summary: dict[str, Any]  # the demo's summary line
    max_rss_mb: float  # the demo process's peak RSS
    wall_s: float
    state_dir: Path
    returncode: int
    dropped: list[Dropped]
    stderr_tail: str
    running_after_drop: bool  # the demo was still running when the last wave was in

    @property
    def spool(self) -> Path:
        return self.state_dir / "spool"


def hostile_waves(junk: int = JUNK_PAIRS) -> list[dict[str, Case]]:
    """The two waves: every hostile kind (CASES and LIVE_CASES), then ``junk`` junk pairs at once."""
    return [{**CASES, **LIVE_CASES}, junk_cases(junk)]


def stage(cases: Mapping[str, Case], directory: Path, png: bytes, prefix: str) -> list[Staged]:
    """Make each case's files in a directory of its own under ``directory``, with the id ``prefix<case>``."""
    out = []
    for n, (case, make) in enumerate(cases.items()):
        where = directory / f"{n:03d}"
        where.mkdir(parents=True)
        tid = f"{prefix}{case}"
        failed_as, expected = make(where, tid, png)
        out.append(Staged(where, Dropped(case, failed_as, expected.replace("{tid}", tid))))
    return out


def drop(staged: Sequence[Staged], inbox: Path) -> None:
    """Every staged file into the inbox by rename: the images (and all that is not a JSON) first, then the
    JSONs, the spool's commit markers."""
    entries = [e for s in staged for e in os.scandir(s.directory)]
    for entry in sorted(entries, key=lambda e: (e.name.endswith(".json"), e.name)):
        os.rename(entry.path, inbox / entry.name)


def _wait_first_target(proc: subprocess.Popen[bytes], done: Path) -> None:
    deadline = time.monotonic() + FIRST_TARGET_S
    while time.monotonic() < deadline and proc.poll() is None:
        if done.is_dir() and any(done.glob("t*.json")):
            return
        time.sleep(0.02)
    raise RuntimeError(f"the demo finished no target within {FIRST_TARGET_S:.0f} s (exit {proc.poll()})")


def run_demo_process(
    state_dir: Path,
    targets: int,
    seed: int,
    locator: str | None = None,
    waves: Sequence[Mapping[str, Case]] = (),
    timeout_s: float = 600.0,
) -> DemoRun:
    """``gangue demo --targets N --seed S --state-dir D`` as a process; with ``waves``, each wave of hostile
    pairs dropped into its spool once its first target is done, WAVE_GAP_S apart."""
    state_dir.mkdir(parents=True, exist_ok=True)
    png = good_png()
    staged = [stage(w, state_dir / "hostile" / f"wave{i}", png, prefix=f"h{i}-") for i, w in enumerate(waves)]
    cmd = [sys.executable, "-c", RUNNER, "demo", "--targets", str(targets), "--seed", str(seed)]
    cmd += ["--state-dir", str(state_dir), "--quiet", *(["--locator", locator] if locator else [])]
    out_path, err_path = state_dir / "demo.out", state_dir / "demo.err"
    running_after_drop = False
    t0 = time.monotonic()
    # Files, not pipes: a demo that logs every refusal must never wait on a full pipe.
    with open(out_path, "wb") as out, open(err_path, "wb") as err:
        proc = subprocess.Popen(cmd, stdout=out, stderr=err, cwd=REPO)
        try:
            if staged:
                _wait_first_target(proc, state_dir / "spool" / "done")
                for n, wave in enumerate(staged):
                    if n:
                        time.sleep(WAVE_GAP_S)
                    drop(wave, state_dir / "spool")
                running_after_drop = proc.poll() is None
            returncode = proc.wait(timeout=timeout_s)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    wall_s = time.monotonic() - t0
    lines = [json.loads(line) for line in out_path.read_text().splitlines() if line.startswith("{")]
    summary: dict[str, Any] = next((x for x in lines if "targets" in x), {})
    rss_kb = next((x["ru_maxrss_kb"] for x in lines if "ru_maxrss_kb" in x), 0)
    stderr_tail = err_path.read_text(errors="replace")[-3000:]
    dropped = [s.dropped for wave in staged for s in wave]
    return DemoRun(summary, rss_kb / 1024, wall_s, state_dir, returncode, dropped, stderr_tail, running_after_drop)


def wrong_refusals(run: DemoRun) -> dict[str, str]:
    """Hostile pairs not refused as expected: case -> what is in failed/ instead of the expected reason."""
    failed = run.spool / "failed"
    out = {}
    for d in run.dropped:
        reason_file = failed / f"{d.failed_as}.reason"
        if not os.path.lexists(reason_file):
            out[d.case] = f"no {reason_file.name} in failed/"
            continue
        first = reason_file.read_text(encoding="utf-8", errors="replace").splitlines()[0]
        if d.expected not in first:
            out[d.case] = f"{first!r} does not say {d.expected!r}"
        elif not any(os.path.lexists(failed / f"{d.failed_as}{ext}") for ext in (".json", ".png")):
            out[d.case] = f"{reason_file.name} without its files beside it"
    return out


def left_over(run: DemoRun) -> list[str]:
    """What is left in the inbox (the spool's own directories aside) and in claimed/."""
    spool = run.spool
    inbox = [n for n in os.listdir(spool) if n not in SUBDIRS]
    return sorted(inbox) + sorted(f"claimed/{n}" for n in os.listdir(spool / "claimed"))


def stray_outcomes(run: DemoRun, targets: int) -> list[str]:
    """Files in done/ that are not the demo's own targets' (a hostile pair taken as a target)."""
    own = {f"t{i:05d}" for i in range(targets)}
    return sorted(n for n in os.listdir(run.spool / "done") if n.split(".")[0] not in own)


def figures(clean: DemoRun, hostile: DemoRun, targets: int) -> dict[str, Any]:
    """The figures of the target: located with and without the hostile files, their refusals, peak RSS."""
    s0, s1 = clean.summary, hostile.summary
    return {
        "targets": targets,
        "located_clean": s0.get("located"),
        "located_hostile": s1.get("located"),
        "lost_hostile": s1.get("lost"),
        "duplicated_hostile": s1.get("duplicated"),
        "refused_own_clean": s0.get("refused"),
        "refused_own_hostile": s1.get("refused"),
        "hostile_pairs": len(hostile.dropped),
        "refused_with_reason": len(hostile.dropped) - len(wrong_refusals(hostile)),
        "wrong_refusals": wrong_refusals(hostile),
        "left_over": left_over(hostile),
        "stray_outcomes": stray_outcomes(hostile, targets),
        "rss_peak_mb_clean": round(clean.max_rss_mb, 1),
        "rss_peak_mb_hostile": round(hostile.max_rss_mb, 1),
        "rss_ratio": round(hostile.max_rss_mb / clean.max_rss_mb, 3) if clean.max_rss_mb else None,
        "wall_s_clean": round(clean.wall_s, 1),
        "wall_s_hostile": round(hostile.wall_s, 1),
    }


def release(run: DemoRun) -> None:
    """Unlink what would outlive the run's directory: the hard link to /etc/passwd in failed/."""
    for d in run.dropped:
        path = run.spool / "failed" / f"{d.failed_as}.png"
        if d.case == "passwd-hardlink-image" and path.is_file() and not path.is_symlink():
            path.unlink()
