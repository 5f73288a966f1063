"""Report PNGs of a calibration, drawn with OpenCV: what a technician looks at before trusting it.

Residual vectors are drawn magnified (the factor is printed) so that sub-pixel errors show: long
arrows all pointing one way mean a systematic error (wrong board size, a bent board, bad intrinsics);
short random ones are what a good calibration looks like.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from appliance.base.errors import CalibrationError
from calibration.belt_plane import BeltResult
from calibration.intrinsics import IntrinsicsResult

GREEN = (60, 200, 60)
RED = (40, 40, 230)
YELLOW = (0, 210, 230)
BLUE = (230, 140, 40)
WHITE = (255, 255, 255)
GREY = (150, 150, 150)
_FONT = cv2.FONT_HERSHEY_SIMPLEX


def _i(v: float) -> int:
    """Nearest integer pixel, for OpenCV's drawing functions."""
    return int(np.rint(v))


def _label(img: np.ndarray, text: str, org: tuple[int, int], colour: tuple[int, int, int], size: float = 0.55) -> None:
    """Text with a dark outline: readable on a white board and on a dark belt alike."""
    cv2.putText(img, text, org, _FONT, size, (0, 0, 0), 4, cv2.LINE_AA)
    cv2.putText(img, text, org, _FONT, size, colour, 1, cv2.LINE_AA)


def _magnification(vectors: np.ndarray, target_px: float, scale: float = 1.0) -> float:
    """A round factor that makes the longest vector about ``target_px`` long on the drawing."""
    longest = float(np.max(np.linalg.norm(vectors, axis=-1))) * scale if len(vectors) else 0.0
    if longest <= 1e-9:
        return 1.0
    raw = target_px / longest
    step = 10 ** math.floor(math.log10(raw))
    return float(max(1.0, max(m * step for m in (1, 2, 5) if m * step <= raw)))


def _text_block(lines: Sequence[tuple[str, tuple[int, int, int]]], width: int, scale: float = 0.55) -> np.ndarray:
    h = 12 + 24 * len(lines)
    img = np.full((h, width, 3), 32, np.uint8)
    for i, (text, colour) in enumerate(lines):
        cv2.putText(img, text, (10, 28 + 24 * i), _FONT, scale, colour, 1, cv2.LINE_AA)
    return img


def _wrap(text: str, width_chars: int) -> list[str]:
    words, lines, cur = text.split(), [], ""
    for w in words:
        if cur and len(cur) + 1 + len(w) > width_chars:
            lines.append(cur)
            cur = w
        else:
            cur = f"{cur} {w}".strip()
    return [*lines, cur] if cur else lines


def _bgr(gray_or_bgr: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(gray_or_bgr, cv2.COLOR_GRAY2BGR) if gray_or_bgr.ndim == 2 else gray_or_bgr.copy()


def _arrows(img: np.ndarray, starts: np.ndarray, vectors: np.ndarray, scale: float, mag: float) -> None:
    for p, d in zip(starts * scale, vectors * scale * mag, strict=True):
        a = (_i(p[0]), _i(p[1]))
        b = (_i(p[0] + d[0]), _i(p[1] + d[1]))
        if a != b:
            cv2.line(img, a, b, RED, 1, cv2.LINE_AA)


def _stack(parts: Sequence[np.ndarray], width: int) -> np.ndarray:
    rows = []
    for p in parts:
        if p.shape[1] != width:
            pad = np.full((p.shape[0], width - p.shape[1], 3), 32, np.uint8)
            p = np.concatenate([p, pad], axis=1)
        rows.append(p)
    return np.concatenate(rows, axis=0)


def write_png(path: str | Path, img: np.ndarray) -> None:
    path = Path(path)
    try:
        ok = cv2.imwrite(str(path), img)
    except cv2.error as exc:
        raise CalibrationError(str(path), f"cannot write report: {exc.err}") from exc
    if not ok:
        raise CalibrationError(str(path), "cannot write report (does the folder exist? is the name a .png?)")


# --- intrinsics ------------------------------------------------------------------------------------------


def intrinsics_report(result: IntrinsicsResult, max_rms_px: float, path: str | Path) -> None:
    width = 1280
    k, d = result.intrinsics.camera_matrix, result.intrinsics.dist_coeffs
    refusal = result.refusal(max_rms_px)
    lines: list[tuple[str, tuple[int, int, int]]] = [
        (f"gangue calibrate intrinsics - {result.board.describe()} - {result.created}", WHITE),
        (
            f"{len(result.views)} views used, {len(result.skipped)} skipped; image {result.image_size[0]}x"
            f"{result.image_size[1]}; RMS {result.rms_px:.3f} px (limit {max_rms_px:g})",
            WHITE,
        ),
        (
            f"fx {k[0, 0]:.2f}  fy {k[1, 1]:.2f}  cx {k[0, 2]:.2f}  cy {k[1, 2]:.2f}   dist "
            + " ".join(f"{v:+.4f}" for v in d.ravel()),
            WHITE,
        ),
    ]
    lines += [(s, RED) for s in _wrap(f"REFUSED: {refusal}", width // 10)] if refusal else [("OK", GREEN)]
    header = _text_block(lines, width)

    # Coverage: every corner of every view on one image-sized canvas; corners should reach the edges,
    # where the distortion is largest, or the model is extrapolated there.
    w, h = result.image_size
    scale = 640.0 / w
    cov = np.full((_i(h * scale), 640, 3), 16, np.uint8)
    all_pts = np.concatenate([v.detection.image_points for v in result.views])
    all_res = np.concatenate([v.residuals for v in result.views])
    mag = _magnification(all_res, 25.0, scale)
    for v in result.views:
        for p in v.detection.image_points * scale:
            cv2.circle(cov, (_i(p[0]), _i(p[1])), 2, GREEN, -1, cv2.LINE_AA)
    _arrows(cov, all_pts, all_res, scale, mag)
    cv2.putText(cov, f"all corners; residuals x{mag:g}", (8, 20), _FONT, 0.5, WHITE, 1, cv2.LINE_AA)

    # Per-view RMS bars, the overall RMS and the limit.
    chart = np.full((cov.shape[0], 640, 3), 24, np.uint8)
    errs = [v.rms_px for v in result.views]
    top = max([*errs, max_rms_px]) * 1.15
    ch, n = chart.shape[0] - 60, max(1, len(errs))
    bw = max(2, int(560 / n))
    for i, e in enumerate(errs):
        x0 = 50 + i * bw
        y0 = 30 + int(ch * (1 - e / top))
        cv2.rectangle(chart, (x0 + 1, y0), (x0 + bw - 2, 30 + ch), RED if e > max_rms_px else BLUE, -1)
    for value, colour, label in ((result.rms_px, GREEN, "RMS"), (max_rms_px, RED, "limit")):
        y = 30 + int(ch * (1 - value / top))
        cv2.line(chart, (45, y), (630, y), colour, 1)
        cv2.putText(chart, f"{label} {value:.2f}", (50, y - 4), _FONT, 0.45, colour, 1, cv2.LINE_AA)
    cv2.putText(chart, "per-view RMS (px)", (8, 20), _FONT, 0.5, WHITE, 1, cv2.LINE_AA)

    # One magnification for every tile, so that the views compare at a glance.
    tile_mag = _magnification(all_res, 15.0, 320.0 / w)
    tiles = [
        _view_tile(v.path, v.detection.image_points, v.residuals, f"{Path(v.path).name} {v.rms_px:.2f} px", tile_mag)
        for v in result.views
    ]
    tiles += [_view_tile(p, None, None, f"{Path(p).name}: {why}", 1.0) for p, why in result.skipped]
    grid_rows = []
    for i in range(0, len(tiles), 4):
        row = tiles[i : i + 4]
        row += [np.full_like(tiles[0], 32)] * (4 - len(row))
        grid_rows.append(np.concatenate(row, axis=1))
    parts = [header, np.concatenate([cov, chart], axis=1), *grid_rows]
    write_png(path, _stack(parts, width))


def _view_tile(path: str, pts: np.ndarray | None, res: np.ndarray | None, label: str, mag: float) -> np.ndarray:
    img = cv2.imread(path, cv2.IMREAD_GRAYSCALE)
    tw = 320
    if img is None:
        tile = np.full((240, tw, 3), 40, np.uint8)
        scale = 1.0
    else:
        scale = tw / img.shape[1]
        tile = _bgr(cv2.resize(img, (tw, _i(img.shape[0] * scale)), interpolation=cv2.INTER_AREA))
    if pts is not None and res is not None:
        for p in pts * scale:
            cv2.circle(tile, (_i(p[0]), _i(p[1])), 2, GREEN, 1, cv2.LINE_AA)
        _arrows(tile, pts, res, scale, mag)
        label = f"{label} x{mag:g}"
    colour = YELLOW if pts is not None else RED
    cv2.rectangle(tile, (0, 0), (tw, 20), (0, 0, 0), -1)
    cv2.putText(tile, label[:48], (4, 15), _FONT, 0.42, colour, 1, cv2.LINE_AA)
    return tile


# --- belt ------------------------------------------------------------------------------------------------


def _nice_step(span: float, lines: int = 10) -> float:
    raw = span / lines
    step = 10 ** math.floor(math.log10(raw))
    return float(min((m * step for m in (1, 2, 5, 10) if m * step >= raw), default=10 * step))


def belt_report(result: BeltResult, image: np.ndarray | None, max_rms_mm: float, path: str | Path) -> None:
    w, h = result.image_size
    canvas = _bgr(image) if image is not None else np.full((h, w, 3), 16, np.uint8)
    scale = min(1.0, 1280.0 / w)
    if scale < 1.0:
        canvas = cv2.resize(canvas, (_i(w * scale), _i(h * scale)), interpolation=cv2.INTER_AREA)
    geo = result.geometry()
    # The belt grid, projected into the raw image: straight on the belt, curved by the lens in the image.
    corners = geo.pixels_to_belt(np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], np.float64))
    lo, hi = corners.min(axis=0), corners.max(axis=0)
    step = _nice_step(float(max(hi - lo)))
    for axis in (0, 1):
        for val in np.arange(math.floor(lo[axis] / step) * step, hi[axis] + step, step):
            t = np.linspace(lo[1 - axis], hi[1 - axis], 60)
            line = np.stack([np.full_like(t, val), t], axis=1) if axis == 0 else np.stack([t, np.full_like(t, val)], 1)
            px = geo.belt_to_pixels(line) * scale
            colour = BLUE if abs(val) < 1e-9 else GREY  # the belt's x = 0 and y = 0 lines
            cv2.polylines(canvas, [np.round(px).astype(np.int32).reshape(-1, 1, 2)], False, colour, 1, cv2.LINE_AA)
    # Axes, drawn from the point a technician can find on the belt: the board's origin corner, else the
    # belt origin when it is in view, else the point under the image centre.
    centre = geo.pixels_to_belt(np.array([[(w - 1) / 2.0, (h - 1) / 2.0]]))[0]
    anchor = np.asarray(result.details.get("board_origin_mm", (0.0, 0.0)), np.float64)
    name = "board origin" if result.method == "board" else "belt origin"
    a_px = geo.belt_to_pixels(anchor.reshape(1, 2))[0]
    if result.method != "board" and not (0 <= a_px[0] < w and 0 <= a_px[1] < h):
        anchor, name = centre, "image centre"
    arrow = step
    o, ax, ay = geo.belt_to_pixels(anchor + np.array([[0.0, 0.0], [arrow, 0.0], [0.0, arrow]])) * scale
    oi = (_i(o[0]), _i(o[1]))
    for end, label in ((ax, "x (travel)"), (ay, "y")):
        e = (_i(end[0]), _i(end[1]))
        cv2.arrowedLine(canvas, oi, e, YELLOW, 2, cv2.LINE_AA, tipLength=0.15)
        _label(canvas, label, (e[0] + 4, e[1] + 4), YELLOW, 0.6)
    cv2.circle(canvas, oi, 7, YELLOW, 2, cv2.LINE_AA)
    _label(canvas, f"{name} ({anchor[0]:.0f}, {anchor[1]:.0f}) mm", (oi[0] + 10, oi[1] - 10), YELLOW)
    # Points and residuals (in pixels: where the point should be in the image, from its belt position).
    expected = geo.belt_to_pixels(result.belt_points)
    res_px = result.image_points - expected
    mag = _magnification(res_px, 30.0, scale)
    for p in result.image_points * scale:
        cv2.circle(canvas, (_i(p[0]), _i(p[1])), 3, GREEN, 1, cv2.LINE_AA)
    _arrows(canvas, result.image_points, res_px, scale, mag)

    mmpx = geo.mm_per_px_at((float(centre[0]), float(centre[1])))
    refusal = result.refusal(max_rms_mm)
    d = result.details
    pose = ""
    if "camera_height_mm" in d:
        pose = f"camera {d['camera_height_mm']:.0f} mm above the board, {d['camera_tilt_deg']:.1f} deg from vertical"
    lines: list[tuple[str, tuple[int, int, int]]] = [
        (f"gangue calibrate belt ({result.method}) - {result.created}", WHITE),
        (
            f"{len(result.image_points)} points; RMS {result.rms_mm:.3f} mm, max {result.max_mm:.3f} mm "
            f"(limit {max_rms_mm:g}); {mmpx:.3f} mm/px at the centre; residuals x{mag:g}",
            WHITE,
        ),
        (
            f"grid {step:g} mm (x = 0 and y = 0 in blue); axes in yellow; points cover {100 * result.coverage:.0f} % "
            "of the image",
            WHITE,
        ),
    ]
    if pose:
        lines.append((pose, WHITE))
    width = max(canvas.shape[1], 900)
    for warn in result.warnings:
        lines += [(s, YELLOW) for s in _wrap(f"warning: {warn}", width // 10)]
    lines += [(s, RED) for s in _wrap(f"REFUSED: {refusal}", width // 10)] if refusal else [("OK", GREEN)]
    write_png(path, _stack([_text_block(lines, width, 0.5), canvas], width))
