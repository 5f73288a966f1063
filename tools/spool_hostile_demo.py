"""Hostile files dropped into a running ``gangue demo``'s spool, against a clean run of the same seed: prints
the figures (located in each run, the hostile pairs refused with the expected reason, what is left over,
peak RSS of each demo process and their ratio) as one JSON object; exit 1 when a check fails.

    python tools/spool_hostile_demo.py --targets 10 --seed 3

The hostile kinds and the harness are the tests' (tests/spool_hostile_cases.py, tests/hostile_demo.py):
every case of the spool's unit tests, the live kinds beyond them, then a burst of junk pairs.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))

from hostile_demo import JUNK_PAIRS, figures, hostile_waves, release, run_demo_process  # noqa: E402

MAX_RSS_RATIO = 1.5  # the target: peak RSS with the hostile files at most 1.5x a clean run's
LOCATED_SLACK = 1  # one target may miss its encoder window while the refusals are handled (stale_encoder)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--targets", type=int, default=10, help="the demo's own targets (default 10)")
    p.add_argument("--seed", type=int, default=3, help="scene seed of both runs (default 3)")
    p.add_argument("--locator", default=None, help="matching backend (default: the demo's)")
    p.add_argument("--junk", type=int, default=JUNK_PAIRS, help=f"junk pairs in the second wave (default {JUNK_PAIRS})")
    p.add_argument("--keep", type=Path, default=None, help="keep both state directories under this directory")
    args = p.parse_args()
    with tempfile.TemporaryDirectory(prefix="gangue-hostile-") as tmp:
        base = args.keep or Path(tmp)
        clean = run_demo_process(base / "clean", args.targets, args.seed, args.locator)
        hostile = run_demo_process(
            base / "hostile", args.targets, args.seed, args.locator, waves=hostile_waves(args.junk)
        )
        out = figures(clean, hostile, args.targets)
        release(hostile)
    located = (out["located_clean"], out["located_hostile"])
    checks = {
        "demos_ran": clean.returncode == 0 and hostile.returncode == 0 and hostile.running_after_drop,
        "every_hostile_pair_refused_with_its_reason": not out["wrong_refusals"] and not out["stray_outcomes"],
        "nothing_left_in_inbox_or_claimed": not out["left_over"],
        "located_as_clean": None not in located and abs(located[0] - located[1]) <= LOCATED_SLACK,
        "nothing_lost_or_duplicated": (out["lost_hostile"], out["duplicated_hostile"]) == (0, 0),
        "rss_within_1.5x": out["rss_ratio"] is not None and out["rss_ratio"] <= MAX_RSS_RATIO,
    }
    out["checks"] = checks
    print(json.dumps(out, indent=2, ensure_ascii=False))
    return 0 if all(checks.values()) else 1


if __name__ == "__main__":
    raise SystemExit(main())
