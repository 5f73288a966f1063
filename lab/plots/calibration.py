"""The residuals of a calibration as plots (``gangue calibrate intrinsics|belt|encoder --plot FILE``).

The report PNG of calibration/report.py draws the residuals on the image; these plot their numbers, the
view a technician compares with the limits:
- intrinsics: every corner's reprojection residual (dx, dy px), each view in a style of its own, with the
  overall RMS and the limit as circles; beside it each view's RMS against the limit;
- belt: each point's residual on the belt (mm, arrows magnified) where the point lies, and the histogram of
  their lengths against the RMS and the limit;
- encoder: each reading's residual (mm) along the travel, with the limit.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from lab.plots import new_figure, styles

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

    from calibration.belt_plane import BeltResult
    from calibration.intrinsics import IntrinsicsResult


def _limit_circle(ax: Axes, radius: float, label: str, style: str, colour: str) -> None:
    t = np.linspace(0.0, 2 * np.pi, 181)
    ax.plot(radius * np.cos(t), radius * np.sin(t), linestyle=style, color=colour, linewidth=1.2, label=label)


def _verdict(value: float, limit: float) -> str:
    return "ok" if value <= limit else "REFUSED"


def intrinsics_figure(result: IntrinsicsResult, max_rms_px: float) -> Figure:
    fig = new_figure(12.0, 6.0)
    scatter, bars = fig.subplots(1, 2, width_ratios=(1.0, 1.2))
    view_styles = styles(len(result.views))
    for v, st in zip(result.views, view_styles, strict=True):
        r = v.residuals
        look = st.line() | {"linestyle": "none"}
        scatter.plot(r[:, 0], r[:, 1], **look, markersize=4, alpha=0.8, label=Path(v.path).name)
    _limit_circle(scatter, result.rms_px, f"RMS {result.rms_px:.3f} px", "-", "0.2")
    longest = max((float(np.abs(v.residuals).max()) for v in result.views if len(v.residuals)), default=0.0)
    if max_rms_px <= 4.0 * longest:
        _limit_circle(scatter, max_rms_px, f"limit {max_rms_px:g} px", "--", "tab:red")
    else:  # far outside the residuals: drawn, the corners would be one blot in the middle
        scatter.plot([], [], linestyle="--", color="tab:red", label=f"limit {max_rms_px:g} px, off the scale")
    scatter.set_aspect("equal", adjustable="datalim")
    scatter.axhline(0.0, color="0.8", linewidth=0.8)
    scatter.axvline(0.0, color="0.8", linewidth=0.8)
    scatter.set_xlabel("dx px (detected - reprojected)")
    scatter.set_ylabel("dy px")
    scatter.set_title("every corner's residual")
    scatter.legend(fontsize=7, loc="upper right", ncols=2 if len(result.views) > 10 else 1)
    names = [Path(v.path).name for v in result.views]
    ys = np.arange(len(names))[::-1]
    bars.barh(ys, [v.rms_px for v in result.views], color=[st.colour for st in view_styles])
    bars.set_yticks(ys, names, fontsize=8)
    bars.axvline(result.rms_px, color="0.2", linestyle="-", linewidth=1.2, label=f"overall RMS {result.rms_px:.3f} px")
    bars.axvline(max_rms_px, color="tab:red", linestyle="--", linewidth=1.2, label=f"limit {max_rms_px:g} px")
    bars.set_xlabel("RMS reprojection error per view, px")
    bars.set_title(f"{len(result.views)} views ({len(result.skipped)} skipped)")
    bars.legend(fontsize=8, loc="lower right")
    fig.suptitle(
        f"gangue calibrate intrinsics, board {result.board.describe()}: RMS {result.rms_px:.3f} px "
        f"({_verdict(result.rms_px, max_rms_px)})"
    )
    return fig


def belt_figure(result: BeltResult, max_rms_mm: float) -> Figure:
    fig = new_figure(12.0, 6.0)
    field, hist = fig.subplots(1, 2, width_ratios=(1.4, 1.0))
    pts, res = result.belt_points, result.residual_mm
    length = np.linalg.norm(res, axis=1)
    span = float(max(np.ptp(pts[:, 0]), np.ptp(pts[:, 1]), 1.0))
    longest = float(length.max()) if length.size else 0.0
    # Magnified so that the longest arrow is a tenth of the points' extent: the pattern shows, not the size.
    mag = 10.0 ** np.floor(np.log10(0.1 * span / longest)) if longest > 0 else 1.0
    field.quiver(
        pts[:, 0], pts[:, 1], res[:, 0] * mag, res[:, 1] * mag, length, angles="xy", scale_units="xy", scale=1.0,
        cmap="viridis", width=0.004,
    )  # fmt: skip
    field.plot(pts[:, 0], pts[:, 1], linestyle="none", marker="o", markersize=3, color="0.3")
    worst = int(np.argmax(length)) if length.size else None
    if worst is not None:
        labels = result.details.get("labels", [])
        name = labels[worst] if worst < len(labels) else f"point {worst}"
        field.annotate(f"worst: {name}, {length[worst]:.3f} mm", pts[worst], textcoords="offset points",
                       xytext=(6, 6), fontsize=8)  # fmt: skip
    field.set_aspect("equal", adjustable="datalim")
    field.invert_yaxis()  # y across the belt, drawn as the camera sees it (y is x turned clockwise)
    field.set_xlabel("x mm (along travel)")
    field.set_ylabel("y mm (across)")
    field.set_title(f"residual on the belt at each point, arrows x{mag:g}")
    # The limit on the same axis unless it is far beyond the residuals (then the bars would be one sliver).
    show_limit = max_rms_mm <= 4.0 * longest
    top = max(1.15 * longest, 1.05 * max_rms_mm if show_limit else 0.0, 1e-6)
    hist.hist(length, bins=np.linspace(0.0, top, 26), color="tab:blue")
    hist.axvline(result.rms_mm, color="0.2", linestyle="-", linewidth=1.2, label=f"RMS {result.rms_mm:.3f} mm")
    if show_limit:
        hist.axvline(max_rms_mm, color="tab:red", linestyle="--", linewidth=1.2, label=f"limit (RMS) {max_rms_mm:g} mm")
    else:
        hist.plot([], [], color="tab:red", linestyle="--", label=f"limit (RMS) {max_rms_mm:g} mm, off the scale")
    hist.set_xlabel("residual length, mm")
    hist.set_ylabel("points")
    hist.set_title(f"{len(length)} points, max {result.max_mm:.3f} mm")
    hist.legend(fontsize=8)
    fig.suptitle(
        f"gangue calibrate belt ({result.method}): RMS {result.rms_mm:.3f} mm ({_verdict(result.rms_mm, max_rms_mm)}), "
        f"{100 * result.coverage:.0f} % of the image covered"
    )
    return fig


def encoder_figure(positions_mm: Sequence[float], residuals_mm: Sequence[float], max_rms_mm: float) -> Figure:
    fig = new_figure(10.0, 4.5)
    ax = fig.add_subplot()
    res = np.asarray(residuals_mm, np.float64)
    rms = float(np.sqrt(np.mean(res**2))) if res.size else 0.0
    ax.plot(positions_mm, res, marker="o", markersize=5, linestyle="-", color="tab:blue", label="reading")
    ax.axhline(0.0, color="0.6", linewidth=0.8)
    for sign in (1.0, -1.0):
        first = sign > 0  # one legend entry for the pair of lines
        ax.axhline(sign * rms, color="0.2", linewidth=1.0, label=f"RMS {rms:.4f} mm" if first else None)
        limit = f"limit (RMS) {max_rms_mm:g} mm" if first else None
        ax.axhline(sign * max_rms_mm, color="tab:red", linestyle="--", linewidth=1.0, label=limit)
    ax.set_xlabel("belt position, mm")
    ax.set_ylabel("residual, mm (reading - straight-line fit)")
    ax.legend(fontsize=8)
    ax.grid(True, color="0.9")
    fig.suptitle(f"gangue calibrate encoder: {len(res)} readings, RMS {rms:.4f} mm ({_verdict(rms, max_rms_mm)})")
    return fig
