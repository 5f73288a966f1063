"""The harder levels (GD-SL, GD-OC, GD-LA, GD-DU): what each draws, absent targets, held-out splits, determinism."""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np
import pytest

from simulator.datasets import (
    CHALLENGE_DATASETS,
    DATASETS,
    DU_EXPOSURE_S,
    DU_SPEED_MPS,
    HELD_OUT_SUFFIX,
    SORTING_SIZE,
    VALIDATION_DATASETS,
    PairScene,
    belt_texture,
    build_scene,
    clear_caches,
    get_dataset,
    held_out_datasets,
    make_pair,
    render_scene,
)
from simulator.hard_scenes import hidden_fraction, motion_blur_px
from simulator.scene import Lighting, Pose2D, Rock, SceneRenderer, apply_lighting, outline_rect

FAMILIES = ("GD-SL", "GD-OC", "GD-LA", "GD-DU")


def test_the_harder_datasets_and_their_held_out_splits() -> None:
    assert list(CHALLENGE_DATASETS) == [*FAMILIES, *(f + HELD_OUT_SUFFIX for f in FAMILIES)]
    codes = {d.code for d in [*DATASETS.values(), *VALIDATION_DATASETS.values(), *CHALLENGE_DATASETS.values()]}
    assert len(codes) == 4 + 1 + 8  # every dataset draws from random streams of its own
    for name in FAMILIES:
        dev, held = get_dataset(name), get_dataset(name.lower() + "-ho")
        assert not dev.held_out and held.held_out and name not in DATASETS
        assert dev.levels == held.levels  # the same conditions, other scenes
        assert dev.levels[-1].name == "absent" and dev.levels[-1].absent
        assert not any(lv.absent for lv in dev.levels[:-1])
    assert set(held_out_datasets()) == {"GD-PH", *(f + HELD_OUT_SUFFIX for f in FAMILIES)}
    assert get_dataset("GD-SL").level_names == ["outside", "far", "absent"]
    assert get_dataset("GD-OC").level_names == ["overlap", "stacked", "absent"]
    assert get_dataset("GD-LA").level_names == ["near", "touching", "absent"]
    assert get_dataset("GD-DU").level_names == ["dust", "water-film", "blur", "mixed", "absent"]
    assert "look-alikes" in get_dataset("GD-LA").level("near").describe()
    assert "1/4000-1/250 s" in get_dataset("GD-DU").level("blur").describe()


@pytest.mark.parametrize(
    ("dataset", "level"),
    [
        pytest.param("GD-SL", "far", marks=pytest.mark.slow),  # ~13 s: its wide view rebuilds many rocks
        ("GD-OC", "stacked"),
        ("GD-LA", "absent"),
        ("GD-DU", "mixed"),
    ],
)
def test_the_harder_pairs_are_deterministic(dataset: str, level: str) -> None:
    a = make_pair(dataset, level, 1)
    clear_caches()  # a fresh process rebuilds belt and rocks: the same pixels come out
    b = make_pair(dataset, level, 1)
    assert np.array_equal(a.recognition, b.recognition) and np.array_equal(a.sorting, b.sorting)
    assert np.array_equal(a.homography, b.homography) and a.search_box == b.search_box and a.truth == b.truth
    held = make_pair(dataset + HELD_OUT_SUFFIX, level, 1)
    assert not np.array_equal(a.sorting, held.sorting)  # the held-out split is other scenes


def _rendered_with_target(scene: PairScene) -> np.ndarray:
    return render_scene(dataclasses.replace(scene, target_absent=False)).sorting


@pytest.mark.parametrize("dataset", FAMILIES)
def test_an_absent_target_is_not_in_the_sorting_image(dataset: str) -> None:
    pair = make_pair(dataset, "absent", 0)
    scene = pair.scene
    assert pair.target_absent and scene.target_absent
    drawn = [r.rock_id for r, _ in [*scene.sorting_clutter, *scene.sorting_over]]
    assert scene.target_sorting.rock_id not in drawn
    # The same scene with its target drawn: the images differ where the target would lie, and only near it
    # (its shadow, the motion blur, JPEG blocks): nothing else of the scene changes.
    there = _rendered_with_target(scene)
    diff = np.abs(there.astype(np.int16) - pair.sorting.astype(np.int16)).max(axis=2) > 6
    inside = np.zeros(SORTING_SIZE[::-1], np.uint8)
    cv2.fillPoly(inside, [np.round(pair.sorting_outline * 16).astype(np.int32)], 1, cv2.LINE_8, 4)
    core = cv2.erode(inside, np.ones((15, 15), np.uint8)).astype(bool)
    for rock, pose in scene.sorting_over:  # GD-OC: where rocks lie on it, the target is not seen either way
        over = scene.sorting_camera.world_to_image(rock.outline_world(pose))
        covered = np.zeros_like(inside)
        cv2.fillPoly(covered, [np.round(over * 16).astype(np.int32)], 1, cv2.LINE_8, 4)
        core &= ~cv2.dilate(covered, np.ones((15, 15), np.uint8)).astype(bool)
    assert core.sum() > 2000 and diff[core].mean() > 0.6, diff[core].mean()
    reach = round(scene.sorting_lighting.blur_px) + 40
    near = cv2.dilate(inside, np.ones((2 * reach + 1, 2 * reach + 1), np.uint8)).astype(bool)
    assert not diff[~near].any()


@pytest.mark.parametrize(("level", "lo", "hi"), [("overlap", 0.10, 0.30), ("stacked", 0.30, 0.60)])
def test_occlusion_hides_the_drawn_fraction(level: str, lo: float, hi: float) -> None:
    for index in range(3):
        scene = build_scene("GD-OC", level, index)
        assert lo <= scene.hidden_fraction <= hi and 1 <= len(scene.sorting_over) <= 2
        target = scene.target_sorting.outline_world(scene.sorting_pose)
        covers = [r.outline_world(p) for r, p in scene.sorting_over]
        assert hidden_fraction(target, covers) == pytest.approx(scene.hidden_fraction)
    # In pixels: the target painted white, the rocks on it black, neutral light; the white left is what shows.
    renderer = SceneRenderer(belt_texture(scene.seed), shadow_strength=0.0)
    white = scene.target_sorting.with_texture(np.full_like(scene.target_sorting.texture, 255))
    black = [(r.with_texture(np.zeros_like(r.texture)), p) for r, p in scene.sorting_over]
    neutral = Lighting(noise_sigma=0.0)
    cam, pose = scene.sorting_camera, scene.sorting_pose

    def lit(rocks: list[tuple[Rock, Pose2D]]) -> int:
        img = renderer.render(cam, rocks, scene.belt_offset_mm, neutral, np.random.default_rng(0))
        return int((img.min(axis=2) > 160).sum())

    visible = lit([(white, pose), *black]) / lit([(white, pose)])
    assert 1.0 - visible == pytest.approx(scene.hidden_fraction, abs=0.02)
    # The truth outline stays the whole rock.
    pair = render_scene(scene)
    assert np.allclose(scene.sorting_camera.image_to_world(pair.sorting_outline), target, atol=1e-6)


def test_motion_blur_is_speed_times_exposure() -> None:
    assert motion_blur_px(4.0, 1 / 250, 0.5) == pytest.approx(32.0)  # 16 mm of travel at 0.5 mm/px
    for level in ("blur", "mixed"):
        for index in range(3):
            scene = build_scene("GD-DU", level, index)
            assert scene.speed_mps is not None and scene.exposure_s is not None
            assert DU_SPEED_MPS[0] <= scene.speed_mps <= DU_SPEED_MPS[1]
            assert DU_EXPOSURE_S[0] <= scene.exposure_s <= DU_EXPOSURE_S[1]
            blur = scene.speed_mps * 1000.0 * scene.exposure_s / scene.conditions.mm_per_px
            assert scene.sorting_lighting.blur_px == pytest.approx(blur)
    # That blur spreads a thin bright line over its length along travel (image x), not across.
    line = np.zeros((40, 200, 3), np.uint8)
    line[:, 100] = 255
    out = apply_lighting(line, Lighting(noise_sigma=0.0, blur_px=blur), np.random.default_rng(0))
    profile = out[20, :, 0].astype(float)
    assert abs(np.count_nonzero(profile) - blur) <= 2.0 and profile.sum() == pytest.approx(255.0, abs=2 * blur)
    assert np.array_equal(out[:, :, 0].max(axis=0), out[20, :, 0])  # the same on every row
    plain = build_scene("GD-DU", "dust", 0)
    assert plain.speed_mps is None and plain.haze > 0.0 and plain.sorting_lighting.blur_px < 3.0


@pytest.mark.parametrize(("level", "lo_mm", "hi_mm"), [("outside", 220.0, 300.0), ("far", 300.0, 1000.0)])
def test_a_large_slip_puts_the_rock_outside_the_search_box(level: str, lo_mm: float, hi_mm: float) -> None:
    for index in range(2):
        pair = make_pair("GD-SL", level, index)
        s = pair.scene
        off = math.hypot(s.predicted_mm[0] - pair.truth.x_mm, s.predicted_mm[1] - pair.truth.y_mm)
        assert lo_mm - 30.0 <= off <= hi_mm + 30.0  # the usual slip, drift and recognition noise on top
        x0, y0, x1, y1 = pair.search_box
        cx, cy = pair.sorting_outline.mean(axis=0)
        assert not (x0 <= cx <= x1 and y0 <= cy <= y1)  # a search of the box alone must miss it
        w, h = SORTING_SIZE
        assert pair.sorting_outline.min() > 0 and pair.sorting_outline[:, 0].max() < w
        assert pair.sorting_outline[:, 1].max() < h  # ... but the whole rock is in the sorting image


def test_look_alikes_share_the_targets_kind_and_size_close_by() -> None:
    for level, most in (("near", 2.0), ("touching", 0.0)):
        scene = build_scene("GD-LA", level, 0)
        assert 1 <= len(scene.look_alikes) <= 4
        target = scene.target_sorting
        t_world = target.outline_world(scene.sorting_pose)
        (_, (length, width), _) = outline_rect(target.outline_mm)
        for rock, pose in scene.look_alikes:
            assert rock.kind == target.kind and rock.rock_id != target.rock_id
            (_, (l2, w2), _) = outline_rect(rock.outline_mm)
            assert l2 == pytest.approx(length, abs=1.0) and w2 == pytest.approx(width, rel=0.05)
            gap = min(
                abs(cv2.pointPolygonTest(t_world.astype(np.float32), (float(x), float(y)), True))
                for x, y in rock.outline_world(pose)
            )
            assert gap <= most * width + 1.0
            assert any(r is rock for r, _ in scene.sorting_clutter)  # drawn
