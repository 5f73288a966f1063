"""Each matcher alone on real photographs under random homographies, no simulator and no pipeline: the check
that a fine-tuned matcher has not forgotten what the published one learned from real photos.

    python tools/matcher_photo_warps.py --matchers lighterglue lighterglue-d4 lighterglue-belt-d4 --trials 6

The scenes are the matcher tests' (tests/photo_scenes.py: a 455 x 360 crop of the photo, the photo seen through
a rotation up to 30 deg, scale 0.7-1.4, mild perspective, gain/offset and noise in a 640 x 480 view), on 7
scikit-image photos and 8 of Debian's opencv-doc images; whole images, the models' keypoint budgets, PROSAC.
A trial succeeds when the mean corner error is <= 3 px. Same seed for every matcher: the same warps.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))

from photo_scenes import _corner_error, _photo, _scene, locate_homography, opencv_photo  # noqa: E402

from appliance.models.runtime import OnnxSettings, load_models  # noqa: E402

SKIMAGE = ("astronaut", "coffee", "chelsea", "rocket", "gravel", "grass", "brick")
OPENCV_DOC = (
    "baboon.jpg",
    "fruits.jpg",
    "building.jpg",
    "home.jpg",
    "graf1.png",
    "leuvenA.jpg",
    "starry_night.jpg",
    "board.jpg",
)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--matchers", nargs="+", default=["lighterglue", "lighterglue-belt-d4"])
    ap.add_argument("--trials", type=int, default=6, help="warps per photo (default 6)")
    ap.add_argument("--photos", nargs="+", help="a subset of the photos (default: all 15)")
    ap.add_argument(
        "--models-dir", type=Path, help="a models folder other than the shipped one (a candidate before it ships)"
    )
    args = ap.parse_args(argv)
    where = {} if args.models_dir is None else {"models_dir": args.models_dir}
    names = list(args.photos or (*SKIMAGE, *OPENCV_DOC))
    photos = {}
    for name in names:
        photo = opencv_photo(name) if "." in name else _photo(name)
        if photo is None:
            raise SystemExit(f"{name}: not found (opencv-doc's images need the Debian package opencv-doc)")
        photos[name] = photo
    print("| matcher | within 3 px | " + " | ".join(names) + " |")
    print("|---|--:|" + "--:|" * len(names))
    for matcher in args.matchers:
        models = load_models(settings=OnnxSettings(matcher=matcher, fallback_matcher="", **where))
        models.warm_up()
        per = []
        for name in names:
            rng = np.random.default_rng(100)
            good = 0
            for _ in range(args.trials):
                rec, sort, h_true = _scene(photos[name], rng)
                h_est, _ = locate_homography(models, rec, sort)
                good += h_est is not None and _corner_error(h_true, h_est) <= 3.0
            per.append(good)
        total = len(names) * args.trials
        print(f"| {matcher} | {sum(per)}/{total} | " + " | ".join(str(g) for g in per) + " |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
