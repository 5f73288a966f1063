"""The plots (lab/plots, matplotlib on Agg): the bench's P-R curves and latency histograms drawn from a results
JSON (the committed run's, as `make doc-tables` redraws docs/bench-plots), and the residual plots of
`gangue calibrate ... --plot FILE`. Styles are checked on the figures' artists, the files by decoding them."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from calibration_scenes import SIZE, belt_to_raw_px, true_geometry, write_intrinsics

from appliance.base.paths import REPO_ROOT
from lab.plots import styles
from lab.plots.bench import latency_histograms, method_styles, pr_figure

RESULTS = REPO_ROOT / "docs" / "bench-results.json"


def gangue(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "appliance", *args], capture_output=True, text=True, timeout=120)


def decodes(path: Path) -> tuple[int, int]:
    assert path.is_file() and path.stat().st_size > 0, path
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert image is not None, f"{path} does not decode as an image"
    return image.shape[1], image.shape[0]


def line_looks(lines: list[Any]) -> list[tuple[tuple[float, ...], str, str]]:
    from matplotlib.colors import to_rgb

    return [(to_rgb(ln.get_color()), ln.get_linestyle(), ln.get_marker()) for ln in lines]


@pytest.fixture(scope="module")
def committed() -> dict[str, Any]:
    doc: dict[str, Any] = json.loads(RESULTS.read_text(encoding="utf-8"))
    return doc


def test_styles_are_distinct_in_colour_line_and_marker() -> None:
    first = styles(20)
    for field in ("colour", "marker"):
        assert len({getattr(s, field) for s in first}) == 20, field
    many = styles(200)
    assert len({(s.colour, s.linestyle, s.marker) for s in many}) == 200


def test_every_method_has_its_own_look_in_the_pr_curves(committed: dict[str, Any]) -> None:
    style = method_styles(committed)
    curves = committed["pr_curves"]["all"]
    assert len(curves) == 17
    fig = pr_figure(curves, "test", style)
    (ax,) = fig.axes
    labelled = [ln for ln in ax.get_lines() if not ln.get_label().startswith("_")]
    assert [ln.get_label().split("  AP")[0] for ln in labelled] == list(curves)
    looks = line_looks(labelled)
    assert len({c for c, _, _ in looks}) == 17, "two methods share a colour"
    assert len({m for _, _, m in looks}) == 17, "two methods share a marker"
    legend = fig.legends[0]
    assert [t.get_text() for t in legend.get_texts()][6] == f"imssp  AP {curves['imssp']['ap']:.3f}"


def test_doc_tables_redraws_the_committed_plots_from_the_results_json(tmp_path: Path) -> None:
    """tools/update_doc_tables.py (`make doc-tables`) draws docs/bench-plots from docs/bench-results.json."""
    spec = importlib.util.spec_from_file_location("update_doc_tables", REPO_ROOT / "tools" / "update_doc_tables.py")
    assert spec is not None and spec.loader is not None
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    written = tool.update_bench_plots(out=tmp_path)
    names = [p.name for p in written]
    assert names == ["pr_all.png", "pr_GD-OT.png", "pr_GD-ST.png", "pr_GD-RT.png", "pr_GD-CX.png", "latency.png"]
    for path in written:
        width, height = decodes(path)
        assert width >= 800 and height >= 400
    # The committed copies are the ones this draws.
    assert sorted(p.name for p in (REPO_ROOT / "docs" / "bench-plots").glob("*.png")) == sorted(names)


def test_latency_histograms_one_panel_per_method_in_its_colour(committed: dict[str, Any]) -> None:
    style = method_styles(committed)
    rng = np.random.default_rng(0)
    times = {n: list(rng.lognormal(np.log(50.0), 0.4, 180)) for n in style}
    fig = latency_histograms(times, "test", style)
    panels = [ax for ax in fig.axes if ax.get_visible()]
    assert len(panels) == 17
    from matplotlib.colors import to_rgb

    faces = [to_rgb(ax.patches[0].get_facecolor()) for ax in panels]
    assert len(set(faces)) == 17 and all(sum(ax.patches[i].get_height() for i in range(40)) == 180 for ax in panels)
    assert panels[6].get_title().startswith("imssp: p50 ")


def _points_csv(path: Path) -> Path:
    uu, vv = np.meshgrid(np.linspace(40, SIZE[0] - 40, 5), np.linspace(40, SIZE[1] - 40, 4))
    mm = np.round(true_geometry().pixels_to_belt(np.stack([uu.ravel(), vv.ravel()], axis=1)), 1)
    px = belt_to_raw_px(mm)
    rows = "".join(f"{u:.2f},{v:.2f},{x},{y}\n" for (u, v), (x, y) in zip(px, mm, strict=True))
    path.write_text("u,v,x_mm,y_mm\n" + rows)
    return path


def test_calibrate_belt_and_encoder_plot_their_residuals(tmp_path: Path) -> None:
    plot = tmp_path / "belt_residuals.png"
    run = gangue(
        "calibrate", "belt", "--points", str(_points_csv(tmp_path / "points.csv")),
        "--intrinsics", str(write_intrinsics(tmp_path / "intr.yaml")), "--out", str(tmp_path / "sorting.yaml"),
        "--counts-per-mm", "10", "--recognition-offset-mm", "1800", "--plot", str(plot),
    )  # fmt: skip
    assert run.returncode == 0, run.stderr
    assert f"wrote {plot}" in run.stdout and decodes(plot)[0] >= 800

    samples = tmp_path / "samples.csv"
    samples.write_text("count,position_mm\n1000,0\n13500,1000\n26020,2000\n38490,3000\n")
    plot = tmp_path / "encoder_residuals.png"
    run = gangue("calibrate", "encoder", "--samples", str(samples), "--plot", str(plot))
    assert run.returncode == 0, run.stderr
    assert f"wrote {plot}" in run.stdout and decodes(plot)[0] >= 800
    # A refused fit still plots first, so the technician sees which reading is off.
    plot.unlink()
    run = gangue("calibrate", "encoder", "--samples", str(samples), "--max-rms-mm", "0.01", "--plot", str(plot))
    assert run.returncode == 2 and "above the limit" in run.stderr and decodes(plot)
    run = gangue("calibrate", "encoder", "--count-a", "1", "--count-b", "9", "--distance-mm", "1", "--plot", str(plot))
    assert run.returncode == 2 and run.stderr.strip() == (
        "gangue: error: --plot needs --samples: two readings fit exactly and have no residual to plot"
    )


def test_without_matplotlib_plot_is_one_clear_line(tmp_path: Path) -> None:
    """A sorter's install has no matplotlib (the plots extra): --plot says so before any work."""
    code = (
        "import sys; sys.modules['matplotlib'] = None\nfrom appliance.cli import main\nsys.exit(main(sys.argv[1:]))\n"
    )
    args = ["calibrate", "encoder", "--samples", str(tmp_path / "none.csv"), "--plot", str(tmp_path / "p.png")]
    run = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, timeout=60)
    assert run.returncode == 2, run.stderr
    assert run.stderr.strip().startswith("gangue: error: --plot needs matplotlib: install the plots extra")
