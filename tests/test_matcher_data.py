"""The matcher's fine-tuning samples are the sorting-time path's own matcher inputs (no torch needed)."""

from __future__ import annotations

import numpy as np
import pytest

from appliance.locator.imssp import ImsspLocator
from appliance.locator.settings import LocatorSettings
from lab.bench.metrics import project
from lab.models.training.data import TRAIN_SEED_BASE
from lab.models.training.matcher_data import networks_locator, pipeline_samples
from simulator.datasets import make_pair


@pytest.fixture(scope="module")
def samples() -> list:
    return pipeline_samples(2)


def test_two_copies_a_scene_at_training_seeds_through_the_levels(samples: list) -> None:
    assert [s.scene for s in samples] == [0, 0, 1, 1]
    assert [s.first for s in samples] == [True, False, True, False]
    assert [s.level for s in samples[::2]] == [("GD-OT", "80cm"), ("GD-OT", "70cm")]
    preselect = LocatorSettings().imssp.sorting_preselect
    for s in samples:
        assert s.kpts0.shape == (len(s.desc0), 2) and s.desc0.shape[1] == 64 and s.src.shape == s.kpts0.shape
        assert s.kpts1.shape == (len(s.desc1), 2) and len(s.kpts1) == preselect and s.dst.shape == s.kpts1.shape
        # Keypoints in the network's own pixels (inside the turned copy / the rescaled crop).
        assert (s.kpts0 >= 0).all() and (s.kpts0 <= np.array(s.size0)).all()
        assert (s.kpts1 >= 0).all() and (s.kpts1 <= np.array(s.size1)).all()
    # Not the benchmark's scene (seed 0) but one of the training seeds.
    bench = make_pair("GD-OT", "80cm", 0)
    train = make_pair("GD-OT", "80cm", 0, TRAIN_SEED_BASE)
    assert not np.array_equal(bench.recognition, train.recognition)
    np.testing.assert_array_equal(samples[0].homography, train.homography)


def test_the_first_copy_holds_true_correspondences_in_sorting_pixels(samples: list) -> None:
    """src (recognition px) projected by the scene's homography lands within 3 px of dst (sorting px) for
    many keypoints, and those true pairs' descriptors agree better in the copy tried first (the turn nearest
    the rock's) than in the second (45 degrees off): what the turned copies are for."""
    for first, second in (samples[0:2], samples[2:4]):
        agreement = []
        for s in (first, second):
            proj = project(s.homography, s.src)
            d = np.linalg.norm(proj[:, None, :] - s.dst[None, :, :], axis=2)
            true = np.flatnonzero(d.min(axis=1) <= 3.0)
            assert len(true) >= 60, len(true)
            agreement.append(float((s.desc0[true] * s.desc1[d[true].argmin(axis=1)]).sum(axis=1).mean()))
        assert agreement[0] > agreement[1] + 0.05, agreement


def test_the_locator_split_gives_what_match_uses() -> None:
    """_match is _sorting_features + _matcher_inputs: the turned copy it reports is the first input's."""
    loc = ImsspLocator(LocatorSettings())
    pair = make_pair("GD-RT", "+90deg", 0, TRAIN_SEED_BASE)
    prepared = loc.prepare(pair.recognition, pair.recognition_outline)
    x0, y0, x1, y1 = pair.search_box
    crop = pair.sorting[y0:y1, x0:x1]
    timings: dict[str, float] = {}
    side = loc._sorting_features(crop, timings, pair.scale_hint, 1.0)
    assert {"resample", "enhance", "features"} <= set(timings) and 0 < side.scale < 1
    first, sub, idx = next(iter(loc._matcher_inputs(prepared.features, side)))
    assert idx is not None and np.array_equal(sub.keypoints, side.features.keypoints[idx])
    ms = loc._match(prepared, crop, {}, pair.scale_hint)
    np.testing.assert_array_equal(ms.all_src, first.keypoints_original)
    np.testing.assert_array_equal(ms.all_dst, side.keypoints)


def test_benchmark_seeds_and_empty_requests_are_refused() -> None:
    with pytest.raises(ValueError, match="benchmark's own scenes"):
        pipeline_samples(1, seed=0)
    with pytest.raises(ValueError, match="scenes and copies must be >= 1"):
        pipeline_samples(0)


def test_a_level_named_twice_gets_its_next_scenes() -> None:
    """``levels`` weights the training: the k-th scene of a level renders at index k, seed base + k."""
    cycle = [("GD-CX", "mixed"), ("GD-CX", "mixed"), ("GD-ST", "0.3alpha")]
    got = pipeline_samples(3, copies=1, levels=cycle)
    assert [s.level for s in got] == cycle and [s.scene for s in got] == [0, 1, 2]
    for s, (ds, lv, k) in zip(
        got, [("GD-CX", "mixed", 0), ("GD-CX", "mixed", 1), ("GD-ST", "0.3alpha", 0)], strict=True
    ):
        np.testing.assert_array_equal(s.homography, make_pair(ds, lv, k, TRAIN_SEED_BASE + k).homography)
    assert not np.array_equal(got[0].homography, got[1].homography)
    # Another first seed, other scenes.
    other = pipeline_samples(1, copies=1, levels=cycle[:1], seed=TRAIN_SEED_BASE + 4000)
    np.testing.assert_array_equal(
        other[0].homography, make_pair("GD-CX", "mixed", 0, TRAIN_SEED_BASE + 4000).homography
    )
    assert not np.array_equal(other[0].homography, got[0].homography)


def test_an_open_locator_gives_the_same_samples(samples: list) -> None:
    """finetune opens one locator for the scenes and the photo warps; its samples are those of one opened
    inside, and a locator with settings besides is refused."""
    locator = networks_locator()
    got = pipeline_samples(1, locator=locator)
    assert len(got) == 2
    for a, b in zip(got, samples[:2], strict=True):
        for name in ("kpts0", "desc0", "kpts1", "desc1", "src", "dst", "homography"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    with pytest.raises(ValueError, match="settings or an open locator, not both"):
        pipeline_samples(1, settings=LocatorSettings(), locator=locator)


def test_unknown_levels_are_refused_with_the_valid_names() -> None:
    with pytest.raises(ValueError, match=r"no level GD-CX/mix; the levels are: GD-OT/80cm, .*GD-CX/mixed"):
        pipeline_samples(1, levels=[("GD-CX", "mix")])
    with pytest.raises(ValueError, match="no levels"):
        pipeline_samples(1, levels=[])
    with pytest.raises(ValueError, match="no level GD-PH/plain"):  # the held-out photo surfaces: never trained on
        pipeline_samples(1, levels=[("GD-PH", "plain")])


def test_finetune_command_takes_levels_a_checkpoint_and_a_scene_seed(capsys: pytest.CaptureFixture[str]) -> None:
    """Parsed without torch: the options reach the command checked (an unknown level stops the parser)."""
    from appliance.cli import build_parser

    args = build_parser().parse_args(
        ["models", "finetune", "--levels", "GD-CX/mixed", "GD-ST/0.3alpha", "GD-CX/mixed", "--init", "a.pt",
         "--scene-seed", "5000"]
    )  # fmt: skip
    assert args.levels == [("GD-CX", "mixed"), ("GD-ST", "0.3alpha"), ("GD-CX", "mixed")]
    assert str(args.init) == "a.pt" and args.scene_seed == 5000
    bare = build_parser().parse_args(["models", "finetune"])
    assert bare.levels is None and bare.init is None and bare.scene_seed is None
    for bad, says in (("GD-CX/mix", "no level GD-CX/mix; the levels are"), ("mixed", "expected DATASET/LEVEL")):
        with pytest.raises(SystemExit):
            build_parser().parse_args(["models", "finetune", "--levels", bad])
        assert says in capsys.readouterr().err


# --- photo-warp samples: the rehearsal on real photographs --------------------------------------------------


def test_photo_warp_samples_hold_true_correspondences_and_are_never_held_out() -> None:
    from appliance.models.runtime import OnnxSettings, load_models
    from lab.models.training.photo_warps import PHOTO_SCENE_BASE, photo_samples, training_photos

    photos = training_photos()
    got = photo_samples(len(photos) + 1, load_models(settings=OnnxSettings()))
    # One per photo in turn, then around again; scene ids below every belt scene's (0, 1, ...): the
    # held-out split takes the last scenes, so a photo sample is always trained on.
    assert [s.level for s in got] == [("photo", n) for n, _ in photos] + [("photo", photos[0][0])]
    assert [s.scene for s in got] == [PHOTO_SCENE_BASE - k for k in range(len(got))]
    assert max(s.scene for s in got) < 0
    for s in got[:3]:
        proj = project(s.homography, s.src)
        d = np.linalg.norm(proj[:, None, :] - s.dst[None, :, :], axis=2)
        assert (d.min(axis=1) <= 3.0).sum() >= 60  # the homography is the warp's
        assert len(s.kpts0) == OnnxSettings().top_k_recognition and s.size1 == (640, 480)
    # Same count and seed: the same samples (the fine-tuning is deterministic).
    again = photo_samples(2, load_models(settings=OnnxSettings()))
    np.testing.assert_array_equal(again[1].desc1, got[1].desc1)
    with pytest.raises(ValueError, match="count must be >= 0"):
        photo_samples(-1, load_models(settings=OnnxSettings()))


def test_training_photos_are_none_of_the_checks() -> None:
    """The rehearsal photos, GD-PH's surfaces and tools/matcher_photo_warps.py's check are three disjoint sets."""
    import importlib.util

    from appliance.base.paths import REPO_ROOT
    from lab.models.training.photo_warps import TRAINING_OPENCV_DOC, TRAINING_SKIMAGE
    from simulator.photos import OPENCV_DOC_PHOTOS, SKIMAGE_PHOTOS

    spec = importlib.util.spec_from_file_location("check", REPO_ROOT / "tools" / "matcher_photo_warps.py")
    assert spec is not None and spec.loader is not None
    check = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(check)
    stem = lambda name: name.rsplit(".", 1)[0]  # noqa: E731  skimage names with or without the extension
    training = {stem(n) for n in (*TRAINING_SKIMAGE, *TRAINING_OPENCV_DOC)}
    gd_ph = {stem(n) for n in (*OPENCV_DOC_PHOTOS, *SKIMAGE_PHOTOS)}
    checked = {stem(n) for n in (*check.SKIMAGE, *check.OPENCV_DOC)}
    assert not training & gd_ph and not training & checked, (training & gd_ph, training & checked)
