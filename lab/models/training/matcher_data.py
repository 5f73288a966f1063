"""Training pairs for fine-tuning the matcher, exactly as the IMSSP pipeline hands them to it (no torch here).

Each sample is one matcher call of the sorting-time path on a benchmark-style scene rendered at a seed the
benchmark never uses (``TRAIN_SEED_BASE + n``): the recognition features of a turned copy (as prepared when
the target arrives) and the pre-selected sorting features of the crop around the tracker's prediction
(resampled to the recognition scale and enhanced), with the scene's true homography. Two samples a scene:
the copy the pipeline tries first and the next one (what a second try sees). Ground truth is then derived
from the homography (:func:`lab.models.training.superglue.ground_truth`), in sorting pixels, the
benchmark's 3 px.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import numpy as np

from appliance.locator.imssp import ImsspLocator
from appliance.locator.settings import LocatorSettings
from lab.models.training.data import TRAIN_SEED_BASE

LogFn = Callable[[str], None]


@dataclass(frozen=True)
class MatcherSample:
    """One matcher call: image 0 = the turned recognition copy, image 1 = the rescaled sorting crop (each
    in its own pixels, what the network sees), and the same keypoints in recognition / sorting pixels."""

    kpts0: np.ndarray  # (M, 2) float32, turned-copy pixels
    desc0: np.ndarray  # (M, 64) float32
    size0: tuple[int, int]  # (w, h) of the turned copy
    kpts1: np.ndarray  # (N, 2) float32, rescaled-crop pixels
    desc1: np.ndarray  # (N, 64) float32
    size1: tuple[int, int]
    src: np.ndarray  # (M, 2) float64, recognition-image pixels of kpts0
    dst: np.ndarray  # (N, 2) float64, sorting-image pixels of kpts1
    homography: np.ndarray  # 3x3, recognition px -> sorting px
    recognition_shape: tuple[int, int]  # (h, w)
    sorting_shape: tuple[int, int]
    level: tuple[str, str]  # (dataset, level) of the scene
    scene: int  # index of the scene this sample came from
    first: bool  # the copy the pipeline tries first


def pipeline_samples(
    scenes: int,
    *,
    seed: int = TRAIN_SEED_BASE,
    copies: int = 2,
    settings: LocatorSettings | None = None,
    levels: Sequence[tuple[str, str]] | None = None,
    log: LogFn | None = None,
    locator: ImsspLocator | None = None,
) -> list[MatcherSample]:
    """``scenes`` scenes, cycling through ``levels`` ((dataset, level) pairs; default every level of every
    benchmark dataset once; a level named twice gets twice the scenes), the k-th scene of a level at index k
    and seed ``seed`` + k (``seed`` >= TRAIN_SEED_BASE, so that no benchmark scene is trained on).
    ``locator``: one already open (its models then serve the caller's other samples too), instead of one
    opened here with ``settings`` (default :func:`networks_locator`'s)."""
    from simulator.datasets import make_pair  # the simulator renders the scenes

    if seed < TRAIN_SEED_BASE:
        raise ValueError(f"seed {seed}: below {TRAIN_SEED_BASE} are the benchmark's own scenes; train on others")
    if scenes < 1 or copies < 1:
        raise ValueError(f"scenes and copies must be >= 1, got {scenes} and {copies}")
    cycle = all_levels() if levels is None else [check_level(ds, lv) for ds, lv in levels]
    if not cycle:
        raise ValueError("no levels to render scenes of")
    if locator is not None and settings is not None:
        raise ValueError("pass settings or an open locator, not both")
    locator = locator or ImsspLocator(settings or _networks_only())
    out: list[MatcherSample] = []
    rendered: dict[tuple[str, str], int] = {}  # scenes of each level so far: the next one's index
    for n in range(scenes):
        ds, lv = cycle[n % len(cycle)]
        k = rendered.get((ds, lv), 0)
        rendered[(ds, lv)] = k + 1
        pair = make_pair(ds, lv, k, seed + k)
        prepared = locator.prepare(pair.recognition, pair.recognition_outline, scale_hint=pair.scale_hint)
        h, w = pair.sorting.shape[:2]
        x0, y0, x1, y1 = pair.search_box
        x0, y0, x1, y1 = max(0, x0), max(0, y0), min(w, x1), min(h, y1)
        side = locator._sorting_features(
            pair.sorting[y0:y1, x0:x1], {}, pair.scale_hint, prepared.features.network_scale
        )
        all_dst = side.keypoints + np.array([x0, y0], np.float64)
        for k, (t, sub, idx) in enumerate(locator._matcher_inputs(prepared.features, side)):
            if k >= copies:
                break
            out.append(
                MatcherSample(
                    kpts0=t.features.keypoints,
                    desc0=t.features.descriptors,
                    size0=t.features.image_size,
                    kpts1=sub.keypoints,
                    desc1=sub.descriptors,
                    size1=sub.image_size,
                    src=t.keypoints_original,
                    dst=all_dst if idx is None else all_dst[idx],
                    homography=np.asarray(pair.homography, np.float64),
                    recognition_shape=(int(pair.recognition.shape[0]), int(pair.recognition.shape[1])),
                    sorting_shape=(h, w),
                    level=(ds, lv),
                    scene=n,
                    first=k == 0,
                )
            )
        if log is not None and (n + 1) % 50 == 0:
            log(f"rendered and extracted {n + 1}/{scenes} scenes ({len(out)} matcher samples)")
    return out


def all_levels() -> list[tuple[str, str]]:
    """Every (dataset, level) of the benchmark's simulated datasets, in the benchmark's order."""
    from simulator.datasets import DATASETS

    return [(d.name, lv) for d in DATASETS.values() for lv in d.level_names]


def check_level(dataset: str, level: str) -> tuple[str, str]:
    """``(dataset, level)`` when it is a level of the benchmark's simulated datasets, else a ValueError that
    lists them. Not ``simulator.datasets.get_dataset``: that also knows GD-PH, which is held out and never
    trained on."""
    valid = all_levels()
    if (dataset, level) not in valid:
        names = ", ".join(f"{d}/{lv}" for d, lv in valid)
        raise ValueError(f"no level {dataset}/{level}; the levels are: {names}")
    return dataset, level


def networks_locator() -> ImsspLocator:
    """The locator the training samples are extracted with: the default settings, networks only."""
    return ImsspLocator(_networks_only())


def _networks_only() -> LocatorSettings:
    """The default settings without the classical second opinion: only the networks' inputs are sampled, so
    its recognition features would be detected for nothing."""
    base = LocatorSettings()
    return replace(base, imssp=replace(base.imssp, second_opinion=""))
