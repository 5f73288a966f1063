"""GD-PH, the held-out validation set: every rock in a real photograph that neither the simulator's textures
nor the matcher fine-tuning ever used. The photos come from Debian's opencv-doc (``make test`` installs it)
and scikit-image; without them these tests skip outside CI and fail in CI."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from locator_support import locate_pair_with

from appliance.base.errors import GangueError
from appliance.base.paths import REPO_ROOT
from appliance.locator.settings import MatchRefineSettings
from lab.bench import report
from lab.bench.command import _datasets
from lab.bench.methods import get_method
from lab.bench.runner import run_bench
from simulator import datasets
from simulator.datasets import DATASETS, VALIDATION_DATASETS, build_scene, get_dataset, make_pair
from simulator.photos import OPENCV_DOC_ENV, OPENCV_DOC_PHOTOS, SKIMAGE_PHOTOS, PhotosMissing, validation_photos
from simulator.scene import RockFactory, photographed


@pytest.fixture(scope="module")
def photos() -> tuple[tuple[str, np.ndarray], ...]:
    try:
        return validation_photos()
    except PhotosMissing as exc:
        if os.environ.get("CI"):
            pytest.fail(f"{exc}: CI must have them (Makefile APT_PACKAGES, the dev extra)")
        pytest.skip(f"{exc} (in CI this fails instead of skipping)")


def test_gd_ph_is_a_held_out_dataset() -> None:
    ds = get_dataset("gd-ph")
    assert ds.name == "GD-PH" and "GD-PH" not in DATASETS and list(VALIDATION_DATASETS) == ["GD-PH"]
    assert ds.level_names == ["plain", "turned", "scaled", "mixed"]
    assert all(lv.photo for lv in ds.levels) and not any(lv.photo for d in DATASETS.values() for lv in d.levels)
    assert "photographed surfaces" in ds.level("mixed").describe()
    assert ds.code not in {d.code for d in DATASETS.values()}  # its own random streams
    with pytest.raises(KeyError, match="valid datasets: GD-OT, GD-ST, GD-RT, GD-CX, GD-PH"):
        get_dataset("GD-XX")


def test_missing_photos_are_named_with_the_fix(tmp_path: Path) -> None:
    empty = tmp_path / "opencv-doc"
    empty.mkdir()
    with pytest.raises(PhotosMissing, match=f"{OPENCV_DOC_PHOTOS[0]}.*install the package opencv-doc"):
        validation_photos(empty)
    tiny = np.full((50, 50), 128, np.uint8)  # an icon, not a surface: counts as missing
    for name in OPENCV_DOC_PHOTOS:
        cv2.imwrite(str(empty / name), np.full((240, 320), 100, np.uint8) if name != "baboon.jpg" else tiny)
    with pytest.raises(PhotosMissing, match=r"unreadable: baboon\.jpg\)"):
        validation_photos(empty)
    cv2.imwrite(str(empty / "baboon.jpg"), np.full((240, 320), 100, np.uint8))
    with pytest.raises(PhotosMissing, match=f"{SKIMAGE_PHOTOS[0]}.*scikit-image"):
        validation_photos(empty, tmp_path / "no-skimage")


def test_photographed_rock_keeps_shape_and_takes_the_photo(photos: tuple[tuple[str, np.ndarray], ...]) -> None:
    factory = RockFactory(0)
    gangue_rock, coal_rock = factory.make("gangue", 5, size_mm=150.0), factory.make("coal", 6, size_mm=150.0)
    a = photographed(gangue_rock, photos[0][1], np.random.default_rng(1))
    again = photographed(gangue_rock, photos[0][1], np.random.default_rng(1))
    other = photographed(gangue_rock, photos[1][1], np.random.default_rng(1))
    assert np.array_equal(a.texture, again.texture)  # deterministic
    assert not np.array_equal(a.texture, other.texture) and not np.array_equal(a.texture, gangue_rock.texture)
    assert (a.rock_id, a.kind, a.texture.shape, a.texture_origin_mm) == (
        gangue_rock.rock_id,
        gangue_rock.kind,
        gangue_rock.texture.shape,
        gangue_rock.texture_origin_mm,
    )
    assert np.array_equal(a.outline_mm, gangue_rock.outline_mm)
    inside = gangue_rock.texture_mask() > 0
    coal = photographed(coal_rock, photos[0][1], np.random.default_rng(1))
    assert coal.texture[coal_rock.texture_mask() > 0].mean() + 30 < a.texture[inside].mean()  # coal stays dark
    assert a.texture[inside].std() > 8  # the photo's detail, not a flat fill
    # The photo's structure is there: the grey texture correlates with a turned/scaled view of the photo more
    # than with the rock's own procedural texture.
    grey = cv2.cvtColor(a.texture, cv2.COLOR_BGR2GRAY).astype(np.float32)[inside]
    own = cv2.cvtColor(gangue_rock.texture, cv2.COLOR_BGR2GRAY).astype(np.float32)[inside]
    assert abs(np.corrcoef(grey, own)[0, 1]) < 0.5


def test_every_gd_ph_rock_wears_a_photo(photos: tuple[tuple[str, np.ndarray], ...]) -> None:
    scene = build_scene("GD-PH", "plain", 0)
    pool = datasets._assets(0)
    rocks = [scene.target_recognition, *(r for r, _ in scene.recognition_clutter if r.kind in ("coal", "gangue"))]
    assert len(rocks) > 5
    for rock in rocks:
        if rock.rock_id >= 1_000_000:
            continue  # the target: its undressed twin is not pooled
        plain = pool.clutter(rock.rock_id - 10_000)
        assert np.array_equal(rock.outline_mm, plain.outline_mm) and not np.array_equal(rock.texture, plain.texture)
    # The seed's datasets keep the procedural pool rocks.
    ot = build_scene("GD-OT", "50cm", 0)
    for rock, _ in ot.recognition_clutter:
        if rock.kind in ("coal", "gangue"):
            assert np.array_equal(rock.texture, pool.clutter(rock.rock_id - 10_000).texture)


def test_gd_ph_pairs_have_ground_truth_and_are_deterministic(photos: tuple[tuple[str, np.ndarray], ...]) -> None:
    pair = make_pair("GD-PH", "turned", 1)
    datasets.clear_caches()  # a fresh process: belt, rocks and photos read again, the same pixels come out
    again = make_pair("GD-PH", "turned", 1)
    assert np.array_equal(pair.sorting, again.sorting) and np.array_equal(pair.recognition, again.recognition)
    # The recognition outline under the true H lands on the sorting outline.
    projected = cv2.perspectiveTransform(pair.recognition_outline.reshape(-1, 1, 2).astype(np.float64), pair.homography)
    assert np.abs(projected.reshape(-1, 2) - pair.sorting_outline).max() < 0.05


def test_bench_runs_on_gd_ph(photos: tuple[tuple[str, np.ndarray], ...]) -> None:
    assert _datasets(["gd-ph"]) == ["GD-PH"] and "GD-PH" not in _datasets(None)  # selectable, never by default
    run = run_bench([get_method("orb-prosac")], ["GD-PH"], 1, progress=False)
    assert [(r.dataset, r.level) for r in run.records] == [("GD-PH", lv) for lv in get_dataset("GD-PH").level_names]
    assert run.errors == 0 and "photographed surfaces" in report.format_report(run)


def test_bench_refuses_gd_ph_without_its_photos(tmp_path: Path) -> None:
    """`gangue bench --datasets GD-PH` with the photos elsewhere: refused before the first pair, named."""
    env = {**os.environ, OPENCV_DOC_ENV: str(tmp_path / "nowhere")}
    out = subprocess.run(
        [sys.executable, "-m", "appliance", "bench", "--pairs", "1", "--methods", "orb-prosac", "--datasets", "GD-PH"],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=REPO_ROOT,
        env=env,
    )
    assert out.returncode == 2, out.stderr
    assert f"photos under {tmp_path / 'nowhere'}" in out.stderr and "Traceback" not in out.stderr
    with pytest.raises(GangueError, match="unknown dataset 'GD-QQ'"):
        _datasets(["GD-QQ"])


def test_matcher_photo_warps_tool_scores_a_matcher() -> None:
    """tools/matcher_photo_warps.py: a matcher alone on real photo warps, a table row per matcher."""
    out = subprocess.run(
        [
            sys.executable,
            str(REPO_ROOT / "tools" / "matcher_photo_warps.py"),
            "--matchers",
            "lighterglue-d3",
            "--trials",
            "1",
            "--photos",
            "astronaut",
        ],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=REPO_ROOT,
    )
    assert out.returncode == 0, out.stderr
    assert "| lighterglue-d3 | 1/1 | 1 |" in out.stdout  # a textured photo under a mild warp: found


def test_prosac_draws_until_confident_near_misses_cannot_hide_the_right_fit(
    photos: tuple[tuple[str, np.ndarray], ...],
) -> None:
    # Among the most confident matches are near-misses (a blurred edge of the photo): stopping at confidence
    # 0.999, PROSAC keeps a model they support, and a refit on every inlier it takes stays there; drawing on
    # to the default confidence, it finds the right one. The refit on the best inliers alone (the default
    # refine.max_matches) recovers even from the early model.
    pair = make_pair("GD-PH", "plain", 20)
    every = {"refine": MatchRefineSettings(max_matches=0)}
    _, default = locate_pair_with(pair, imssp=every)
    _, early = locate_pair_with(pair, geometry={"confidence": 0.999}, imssp=every)
    assert default < 1.5 and early > 2.5, (default, early)
    _, early_best = locate_pair_with(pair, geometry={"confidence": 0.999})
    assert early_best < 1.5, early_best
