"""A target partly under other rocks (GD-OC): found from the part that is visible, the grasp from its whole outline;
refused as ``occluded`` when too little of it is visible; never found where it is absent."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from appliance.locator import LocateResult, Locator, open_locator
from appliance.locator.fit import OCCLUDED, VISIBLE_MIN_CELLS, appearance_verdict
from appliance.locator.geometry import Appearance, appearance, project
from appliance.locator.settings import GeometrySettings, LocatorSettings
from appliance.locator.types import to_grey32
from appliance.service.status_words import ErrorCodes, LastError
from drivers.plc.register_map import load_register_map
from lab.bench.metrics import localization_errors
from simulator.datasets import Pair, build_scene, make_pair, render_scene
from simulator.hard_scenes import place_occluders

GEOMETRY = GeometrySettings()


@pytest.fixture(scope="module")
def stacked() -> Pair:
    return make_pair("GD-OC", "stacked", 0)  # 56 % of it under two rocks


@pytest.fixture(scope="module")
def locator() -> Locator:
    return open_locator(LocatorSettings())  # the defaults


def locate(locator: Locator, pair: Pair) -> LocateResult:
    return locator.locate(
        pair.recognition, pair.recognition_outline, pair.sorting, pair.search_box, pair.scale_hint, global_search=False
    )


def buried(index: int, goal: float) -> Pair:
    """GD-OC's stacked scene ``index`` with its rocks and two more pushed over the target until ``goal`` of it
    is hidden (what the level draws, only more)."""
    scene = build_scene("GD-OC", "stacked", index)
    outline = scene.target_sorting.outline_world(scene.sorting_pose)
    rocks = [r for r, _ in scene.sorting_over] + [r for r, _ in scene.sorting_clutter[:2]]
    over, hidden = place_occluders(outline, rocks, np.random.default_rng([index, 99]), goal)
    return render_scene(dataclasses.replace(scene, sorting_over=tuple(over), hidden_fraction=hidden))


def test_under_the_true_pose_the_visible_part_agrees_and_a_wrong_place_shows_none(stacked: Pair) -> None:
    """Over half of this rock lies under others: its outline as a whole correlates below min_appearance, but its
    cells that are still visible agree on their own, and they are as many as the part of it that is visible."""
    pair = stacked
    hidden = pair.scene.hidden_fraction
    assert 0.5 < hidden < 0.6
    rec = to_grey32(pair.recognition)
    looks = appearance(rec, pair.recognition_outline, pair.sorting, pair.homography, GEOMETRY.min_appearance)
    assert looks.score is not None and looks.score < GEOMETRY.min_appearance
    assert looks.visible is not None and GEOMETRY.min_visible_fraction <= looks.visible <= 1.0 - hidden + 0.05
    assert appearance_verdict(looks, GEOMETRY) is None
    # The same outline 30 px off lies on other texture: no cell agrees, another rock.
    off = np.array([[1, 0, 30.0], [0, 1, -20.0], [0, 0, 1]]) @ pair.homography
    elsewhere = appearance(rec, pair.recognition_outline, pair.sorting, off, GEOMETRY.min_appearance)
    assert elsewhere.agreeing < VISIBLE_MIN_CELLS and appearance_verdict(elsewhere, GEOMETRY) == "appearance"
    # Without a cell threshold only the whole outline is measured.
    assert appearance(rec, pair.recognition_outline, pair.sorting, pair.homography).visible is None


@pytest.mark.parametrize(
    ("looks", "verdict"),
    [
        (Appearance(0.8, 1.0, 30, 30), None),  # the whole outline agrees
        (Appearance(0.3, 0.4, 30, 12), None),  # partly under others, the visible part agrees
        (Appearance(0.2, 0.15, 30, 5), OCCLUDED),  # it is there, too little of it visible
        (Appearance(0.1, 0.05, 40, 2), "appearance"),  # a few cells agree by chance: another rock
        (Appearance(0.1, 0.75, 4, 3), "appearance"),  # too few cells agree to show anything
        (Appearance(None), None),  # too little in view: the check abstains
    ],
)
def test_the_verdict_of_the_appearance_check(looks: Appearance, verdict: str | None) -> None:
    assert appearance_verdict(looks, GEOMETRY) == verdict


def test_a_rock_partly_under_others_is_located_and_its_grasp_is_its_whole_outline(
    locator: Locator, stacked: Pair
) -> None:
    pair = stacked
    result = locate(locator, pair)
    assert result.found, result.summary()
    assert result.appearance is not None and result.appearance < GEOMETRY.min_appearance
    assert result.visible is not None and result.visible >= GEOMETRY.min_visible_fraction
    # The outline is the whole rock's, hidden part included, carried by the homography.
    assert result.homography is not None and result.polygon is not None
    truth = project(pair.homography, pair.recognition_outline)
    assert np.abs(result.polygon - truth).max() < 3.0
    grasp = pair.geometry.grasp_from_polygon(result.polygon, result.axis)
    centre_mm, angle_deg = localization_errors(grasp, pair.truth)
    assert centre_mm < 5.0 and angle_deg < 2.0


def test_a_rock_mostly_under_others_is_refused_as_occluded(locator: Locator) -> None:
    pair = buried(8, 0.85)  # about four fifths of it hidden
    assert pair.scene.hidden_fraction > 0.75
    result = locate(locator, pair)
    assert not result.found and result.reason == OCCLUDED, result.summary()
    assert result.visible is not None and 0.1 <= result.visible < GEOMETRY.min_visible_fraction
    assert result.detail == f"{100 * result.visible:.0f} % of its outline visible"
    assert result.rect is None  # no grasp


def test_an_absent_rock_is_not_found_where_rocks_lie_on_its_place(locator: Locator) -> None:
    pair = make_pair("GD-OC", "absent", 0)
    result = locate(locator, pair)
    assert not result.found and result.rect is None, result.summary()
    assert result.reason != OCCLUDED  # nothing of it is there to be seen


def test_the_plc_reads_occluded_as_its_own_error_code() -> None:
    rmap = load_register_map()
    codes = ErrorCodes(rmap)
    last = LastError(codes)
    last.note(OCCLUDED, fallback="not_found")
    assert (last.name, last.code) == (OCCLUDED, codes.code(OCCLUDED)) and last.code != codes.code("not_found")
