"""Time two folders of exported models against each other, file by file, and check that they agree: the
extractors on real photos (Debian's opencv-doc images) at crop sizes the pipeline uses, the matchers on
XFeat features of two of those photos at the pipeline's keypoint counts. Runs alternate between the two
files on the same input, so a change of the VM's speed hits both alike.

    python tools/compare_models.py OLD_DIR models/ --runs 40

Prints p50 ms of each and how far their outputs differ. Needs only the runtime environment (.venv).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from appliance.models.runtime import Extractor, Matcher, OnnxSettings, read_manifest  # noqa: E402

PHOTOS = Path("/usr/share/doc/opencv-doc/examples/data")
CROP_SIZES = ((320, 240), (416, 416), (455, 360))  # (width, height)
KEYPOINTS = ((150, 256), (250, 256), (350, 256), (512, 512))  # (recognition, sorting)


def _alternate(a: Callable[[], object], b: Callable[[], object], runs: int) -> tuple[float, float]:
    ta: list[float] = []
    tb: list[float] = []
    for _ in range(runs):
        for f, out in ((a, ta), (b, tb)):
            t0 = time.perf_counter()
            f()
            out.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(ta), statistics.median(tb)


def _photos() -> list[np.ndarray]:
    images = [cv2.imread(str(p)) for p in sorted(PHOTOS.glob("*.jpg"))]
    found = [i for i in images if i is not None and min(i.shape[:2]) >= 200]
    if len(found) < 2:
        raise SystemExit(f"{PHOTOS}: needs the opencv-doc package (two photos of at least 200 px)")
    return found


def _session_options(settings: OnnxSettings) -> dict[str, Any]:
    """The service's ONNX Runtime options (threads, spinning)."""
    return {"threads": settings.threads, "spinning": settings.allow_spinning, "spin_between_runs": False}


def compare_extractors(old: Path, new: Path, top_k: int, runs: int, settings: OnnxSettings) -> None:
    opts = _session_options(settings)
    a = Extractor(old, top_k_max=top_k, default_top_k=top_k, **opts)
    b = Extractor(new, top_k_max=top_k, default_top_k=top_k, **opts)
    photo = _photos()[3]
    for size in CROP_SIZES:
        img = cv2.resize(photo, size)
        fa, fb = a.extract(img), b.extract(img)
        same = {tuple(k) for k in fa.keypoints.round(3)} == {tuple(k) for k in fb.keypoints.round(3)}
        order = np.lexsort(fa.keypoints.T), np.lexsort(fb.keypoints.T)
        cos = float((fa.descriptors[order[0]] * fb.descriptors[order[1]]).sum(1).min()) if same else float("nan")
        ma, mb = _alternate(lambda img=img: a.extract(img), lambda img=img: b.extract(img), runs)
        print(f"  {size[0]}x{size[1]}: {ma:.1f} -> {mb:.1f} ms; keypoint sets equal: {same}, "
              f"min descriptor cos {cos:.6f}")  # fmt: skip


def compare_matchers(old: Path, new: Path, extractor: Path, runs: int, settings: OnnxSettings) -> None:
    opts = _session_options(settings)
    a, b = Matcher(old, **opts), Matcher(new, **opts)
    photos = _photos()
    xfeat = Extractor(extractor, top_k_max=512, **opts)
    rec = xfeat.extract(cv2.resize(photos[3], (455, 360)), top_k=512)
    sort = xfeat.extract(cv2.resize(photos[3], (416, 416)), top_k=512)
    for n0, n1 in KEYPOINTS:
        args = (
            rec.keypoints[:n0], rec.descriptors[:n0], sort.keypoints[:n1], sort.descriptors[:n1],
            rec.image_size, sort.image_size,
        )  # fmt: skip
        ra, rb = a.match(*args), b.match(*args)
        ca = {tuple(m): c for m, c in zip(ra.matches.tolist(), ra.confidences.tolist(), strict=True)}
        cb = {tuple(m): c for m, c in zip(rb.matches.tolist(), rb.confidences.tolist(), strict=True)}
        differ = len(ca.keys() ^ cb.keys())  # a match at the threshold may flip
        diff = max((abs(ca[m] - cb[m]) for m in ca.keys() & cb.keys()), default=float("nan"))
        ma, mb = _alternate(lambda args=args: a.match(*args), lambda args=args: b.match(*args), runs)
        print(f"  {n0} x {n1} keypoints: {ma:.1f} -> {mb:.1f} ms; {len(ra)} matches, {differ} in one only, "
              f"max confidence diff {diff:.1e}")  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("old", type=Path, help="folder of the models before (manifest.json and .onnx files)")
    ap.add_argument("new", type=Path, help="folder of the models after")
    ap.add_argument("--runs", type=int, default=40, help="timed runs of each file per input (default 40)")
    args = ap.parse_args(argv)
    settings = OnnxSettings()
    old, new = read_manifest(args.old)["models"], read_manifest(args.new)["models"]
    # The matchers' inputs: XFeat features, from the new folder's sorting extractor (top-K 512).
    extractor = next(args.new / e["file"] for e in new.values() if e.get("role") == "sorting_extractor")
    for name, entry in new.items():
        if name not in old or entry.get("role") not in ("extractor", "sorting_extractor", "matcher"):
            continue
        print(f"{name} ({entry['role']}): {args.old / old[name]['file']} -> {args.new / entry['file']}")
        if entry["role"] == "matcher":
            compare_matchers(args.old / old[name]["file"], args.new / entry["file"], extractor, args.runs, settings)
        else:
            top_k = int(entry["export"]["top_k"])
            compare_extractors(args.old / old[name]["file"], args.new / entry["file"], top_k, args.runs, settings)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
