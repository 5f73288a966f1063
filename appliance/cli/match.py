"""``gangue match``: locate the target of one recognition image in one sorting image."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from appliance.base.errors import GangueError
from appliance.base.textfile import read_problem
from appliance.cli.exits import EXIT_NOT_FOUND, EXIT_OK


def read_image(path: Path) -> np.ndarray:
    """A colour image, or a GangueError naming the file (OpenCV itself only warns on stderr)."""
    import cv2

    if not path.is_file():
        raise GangueError(f"{path}: no such image file")
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise GangueError(f"{path}: cannot read image (not an image file OpenCV can decode?)")
    return img


def read_target(path: Path) -> dict[str, Any]:
    """The recognition JSON of ``--target``: a JSON object, or a GangueError naming the file."""
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise GangueError(f"--target {path}: cannot read: {read_problem(exc)}") from None
    try:
        doc = json.loads(text)
    except ValueError as exc:
        raise GangueError(f"--target {path}: not valid JSON: {exc}") from None
    if not isinstance(doc, dict):
        raise GangueError(f"--target {path}: expected a JSON object (a recognition target), got {type(doc).__name__}")
    return doc


def cmd_match(args: argparse.Namespace) -> int:
    from appliance.config import load_config
    from appliance.locator import open_locator
    from appliance.locator.settings import LocatorSettings
    from appliance.spool import parse_recognition

    settings = load_config(args.config).locator if args.config else LocatorSettings()
    rec, sort = read_image(args.recognition), read_image(args.sorting)
    if args.target is not None:
        doc = read_target(args.target)
        polygon = parse_recognition(doc, args.target.stem, rec, {doc.get("class", "gangue"): 1}).polygon
    else:
        h, w = rec.shape[:2]
        polygon = np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], np.float32)
    box = None
    if args.box:
        try:
            x0, y0, x1, y1 = (int(v) for v in args.box.split(","))
        except ValueError:
            raise GangueError(f"--box: expected x0,y0,x1,y1 in sorting pixels, got {args.box!r}") from None
        box = (x0, y0, x1, y1)
    locator = open_locator(settings)
    result = locator.locate(rec, polygon, sort, box, args.scale_hint)
    summary = result.summary()
    if args.json:
        print(json.dumps(summary))
    else:
        if result.found and result.rect is not None:
            r = result.rect
            print(
                f"found: centre ({r.x_mm:.1f}, {r.y_mm:.1f}) px, angle {r.angle_deg:.1f} deg, "
                f"{r.length_mm:.1f} x {r.width_mm:.1f} px, {result.inliers}/{result.matches} inliers, "
                f"{result.timings_ms.get('total', 0):.1f} ms"
            )
        else:
            print(f"not found: {result.reason} ({result.inliers}/{result.matches} inliers)")
    return EXIT_OK if result.found else EXIT_NOT_FOUND


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    match = subparsers.add_parser("match", help="locate the target of one recognition image in one sorting image")
    match.add_argument("recognition", type=Path)
    match.add_argument("sorting", type=Path)
    match.add_argument("--target", type=Path, help="recognition JSON giving the target box/outline")
    match.add_argument("--config", type=Path, help="take the locator settings from this configuration")
    match.add_argument("--box", help="search only this sorting-image box: x0,y0,x1,y1 (pixels)")
    match.add_argument(
        "--scale-hint", type=float, default=None, help="expected sorting pixels per recognition pixel, if known"
    )
    match.add_argument("--json", action="store_true", help="print the result as JSON")
    match.set_defaults(func=cmd_match)
