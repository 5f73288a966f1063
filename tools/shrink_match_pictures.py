"""Copy the benchmark's match pictures for the README into docs/bench-plots/matches, downscaled.

``gangue bench --plots DIR`` writes every method's match picture at full size (about 90 MB for a run);
the repository keeps imssp, sift-prosac and orb-prosac on the first and last level of each dataset,
at most 1200 px wide, as JPEG.

    python tools/shrink_match_pictures.py /work/runs/plots/matches
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from simulator.datasets import DATASETS  # noqa: E402

METHODS = ("imssp", "sift-prosac", "orb-prosac")
WIDTH = 1200
QUALITY = 85


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("source", type=Path, help="the matches/ folder written by gangue bench --plots")
    p.add_argument("--out", type=Path, default=ROOT / "docs" / "bench-plots" / "matches")
    args = p.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    missing = []
    for method in METHODS:
        for ds in DATASETS.values():
            for level in (ds.level_names[0], ds.level_names[-1]):
                src = args.source / f"{method}_{ds.name}_{level}.png"
                img = cv2.imread(str(src), cv2.IMREAD_COLOR)
                if img is None:
                    missing.append(src.name)
                    continue
                if img.shape[1] > WIDTH:
                    h = round(img.shape[0] * WIDTH / img.shape[1])
                    img = cv2.resize(img, (WIDTH, h), interpolation=cv2.INTER_AREA)
                dst = args.out / f"{src.stem}.jpg"
                cv2.imwrite(str(dst), img, [cv2.IMWRITE_JPEG_QUALITY, QUALITY])
                print(f"{dst.relative_to(ROOT) if dst.is_relative_to(ROOT) else dst}: {img.shape[1]}x{img.shape[0]}")
    if missing:
        print(f"missing in {args.source}: {', '.join(missing)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
