"""The superpoint+superglue backend with the shipped weights trained in this project (ONNX Runtime only, no torch):
integrity, the graph contract, homography recovery on photos the training never saw (Debian's opencv-doc),
and the locator on rendered rocks."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from photo_scenes import _corner_error, _scene, opencv_photo
from photo_scenes import locate_homography as _locate
from test_locator_imssp import SCALE_HINT, box_around, render_pair

from appliance.locator import Locator, open_locator
from appliance.locator.settings import LocatorSettings
from appliance.models.runtime import SPSG_MODELS_DIR, Models, SpsgOnnxSettings, load_models, read_manifest
from simulator.scene import BeltTexture, SceneRenderer

SETTINGS = SpsgOnnxSettings()
# Held out: none of these photos is in the training data (skimage photos and simulator scenes).
HELD_OUT = ["baboon.jpg", "building.jpg", "fruits.jpg", "home.jpg", "starry_night.jpg", "leuvenA.jpg"]


@pytest.fixture(scope="module")
def models() -> Models:
    m = load_models(settings=SETTINGS)
    m.warm_up()
    return m


def test_shipped_models_are_the_trained_ones_and_load_by_role(models: Models) -> None:
    manifest = read_manifest(SPSG_MODELS_DIR)
    roles = {name: e["role"] for name, e in manifest["models"].items()}
    assert roles == {"superpoint": "extractor", "superglue": "matcher"}
    assert models.extractor.model_path.name == "superpoint.onnx"
    assert models.matcher.takes_scores and models.matcher.descriptor_dim == 128
    for entry in manifest["models"].values():  # provenance: our own checkpoint and the recipe that made it
        recipe = entry["source"]["recipe"]
        assert recipe["seed"] == 0 and recipe["preset"] == "small" and "converted_from" not in recipe
        assert (SPSG_MODELS_DIR / "training" / entry["source"]["checkpoint"]).is_file()
    assert SETTINGS.match_threshold == pytest.approx(0.05)


def test_homography_recovered_on_held_out_photos(models: Models) -> None:
    """Weaker than XFeat + LighterGlue (which recovers every warp of test_models): the small networks trained
    here recover most warps of held-out photos to <= 3 px, not all (baboon fur and the brush strokes of
    starry_night defeat them)."""
    if opencv_photo(HELD_OUT[0]) is None:
        if os.environ.get("CI"):
            pytest.fail("opencv-doc is not installed (make test installs it)")
        pytest.skip("opencv-doc is not installed (apt-get install opencv-doc)")
    errors: dict[str, list[float]] = {}
    for name in HELD_OUT:
        photo = opencv_photo(name)
        assert photo is not None, name
        rng = np.random.default_rng(100)
        for _ in range(3):
            rec, sort, h_true = _scene(photo, rng)
            h_est, _ = _locate(models, rec, sort)
            errors.setdefault(name, []).append(_corner_error(h_true, h_est) if h_est is not None else np.inf)
    ok = {name: sum(e <= 3.0 for e in errs) for name, errs in errors.items()}
    for name in ("building.jpg", "home.jpg", "leuvenA.jpg"):  # structured scenes: every warp
        assert ok[name] == 3, f"{name}: mean corner errors {np.round(errors[name], 2)} px"
    assert sum(ok.values()) >= 12, {n: np.round(e, 1).tolist() for n, e in errors.items()}


@pytest.fixture(scope="module")
def spsg() -> Locator:
    loc = open_locator(LocatorSettings(backend="superpoint+superglue"))
    assert loc.backend_name == "superpoint+superglue"
    loc.warm_up()
    return loc


def test_locator_finds_rendered_rocks_any_way_up(spsg: Locator) -> None:
    """A sweep, not three hand-picked rocks: the small networks miss some rocks (the shipped weights find 13
    of these 15 on an AVX-512 machine: 3/5 unturned, 5/5 at 90 degrees, 5/5 at 180), but what they find is
    in the right place. A pipeline fault (turns, crop, scale) drops whole columns of this table."""
    renderer = SceneRenderer(BeltTexture(11))
    hits: dict[float, int] = {}
    misplaced = []
    for seed in range(1, 6):
        for turn, kind in ((0, "gangue"), (90, "gangue"), (180, "coal")):
            rec, polygon, sort, truth = render_pair(renderer, seed, turn, kind)
            r = spsg.locate(rec, polygon, sort, box_around(truth), SCALE_HINT)
            if not r.found:
                continue
            assert r.polygon is not None
            err = float(np.linalg.norm(r.polygon.mean(axis=0) - truth.mean(axis=0)))
            hits[turn] = hits.get(turn, 0) + (err < 3.0)
            if err >= 5.0:  # found but wrong is what the PLC must never get
                misplaced.append((seed, turn, round(err, 1)))
    assert not misplaced, misplaced
    assert sum(hits.values()) >= 10 and min(hits.get(t, 0) for t in (0, 90, 180)) >= 2, hits


def test_unrelated_pair_is_not_found(spsg: Locator) -> None:
    renderer = SceneRenderer(BeltTexture(11))
    rec, polygon, _, _ = render_pair(renderer, 7, 0)
    _, _, other, truth = render_pair(renderer, 8, 0, "coal")
    r = spsg.locate(rec, polygon, other, box_around(truth), SCALE_HINT)
    assert not r.found and r.reason is not None
    # The seed's networks are measured alone: locator.imssp.second_opinion does not apply to them.
    assert spsg.second_opinion is None and "second_opinion" not in r.timings_ms


def test_models_dir_is_the_shipped_one() -> None:
    assert Path(SETTINGS.models_dir) == SPSG_MODELS_DIR and (SPSG_MODELS_DIR / "README.md").is_file()
