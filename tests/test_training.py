"""Self-supervised SuperPoint/SuperGlue training (export environment only: needs torch).

Run as ``nice -n 19 .venv-export/bin/python -m pytest tests/test_training.py``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from export_support import export_tooling

from lab.models.training.homography import (
    ADAPTATION,
    PAIRS,
    inside,
    photometric,
    sample_homography,
    warp_points,
)
from lab.models.training.shapes import PRIMITIVES, render_shapes

pytestmark = export_tooling("torch").marks


def _neighbourhood_range(img: np.ndarray, p: np.ndarray, r: int = 2) -> float:
    x, y = round(p[0]), round(p[1])
    patch = img[max(0, y - r) : y + r + 1, max(0, x - r) : x + r + 1]
    return float(patch.max() - patch.min())


@pytest.mark.parametrize("primitive", ["polygon", "checkerboard", "cube", "star", "stripes", "lines"])
def test_shape_corners_lie_on_intensity_changes(primitive: str) -> None:
    rng = np.random.default_rng(3)
    found = 0
    for _ in range(10):
        img, pts = render_shapes(rng, (128, 160), primitives=(primitive,), noise=0.0, blur=0.0)
        assert img.dtype == np.float32 and img.shape == (128, 160)
        assert img.min() >= 0.0 and img.max() <= 1.0
        assert pts.ndim == 2 and pts.shape[1] == 2
        assert inside(pts, img.shape).all()
        for p in pts:
            assert _neighbourhood_range(img, p) > 0.05, (primitive, p)
        found += len(pts)
    assert found > 0


def test_polygon_vertices_are_corners_and_occlusion_drops_them() -> None:
    rng = np.random.default_rng(0)
    for _ in range(20):  # a polygon that lies wholly inside the image
        img, pts = render_shapes(rng, primitives=("polygon",), noise=0.0, blur=0.0)
        if len(pts) >= 3:
            break
    assert 3 <= len(pts) <= 4
    # every vertex is a pixel where the shape meets the background: the 5x5 patch holds both levels
    for p in pts:
        assert _neighbourhood_range(img, p) >= 40 / 255 - 1e-6
    # ellipses have no corners; drawn alone they give none
    _, none = render_shapes(np.random.default_rng(1), primitives=("ellipses",))
    assert len(none) == 0
    assert set(PRIMITIVES) >= {"lines", "polygon", "star", "checkerboard", "stripes", "cube", "ellipses"}


def test_render_is_deterministic() -> None:
    a = render_shapes(np.random.default_rng(7))
    b = render_shapes(np.random.default_rng(7))
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])


def test_homography_round_trip_and_stays_inside() -> None:
    rng = np.random.default_rng(5)
    shape = (240, 320)
    for cfg in (PAIRS, ADAPTATION):
        for _ in range(20):
            hom = sample_homography(rng, shape, cfg)
            pts = rng.uniform(0, 300, (50, 2))
            back = warp_points(warp_points(pts, hom), np.linalg.inv(hom))
            np.testing.assert_allclose(back, pts, atol=1e-6)
            # the warped frame's corners come from inside the source image (no empty border)
            corners = np.array([[0, 0], [319, 0], [319, 239], [0, 239]], np.float64)
            src = warp_points(corners, np.linalg.inv(hom))
            assert inside(src, shape, border=-1e-3).all()


def test_warp_points_agrees_with_warp_perspective() -> None:
    rng = np.random.default_rng(11)
    shape = (240, 320)
    hom = sample_homography(rng, shape, PAIRS)
    p = np.array([[160.0, 120.0]])
    q = warp_points(p, hom)[0]
    img = np.zeros(shape, np.float32)
    # a small blob around p in the source; its centroid after warpPerspective lands on warp_points(p)
    src = warp_points(q[None], np.linalg.inv(hom))[0]
    cv2.circle(img, (round(src[0]), round(src[1])), 3, 1.0, -1)
    warped = cv2.warpPerspective(img, hom, (320, 240))
    ys, xs = np.nonzero(warped > 0.5)
    centroid = np.array([xs.mean(), ys.mean()])
    assert np.linalg.norm(centroid - warp_points(np.array([[round(src[0]), round(src[1])]]), hom)[0]) < 1.0


def test_photometric_is_deterministic_and_bounded() -> None:
    img = np.random.default_rng(0).uniform(0, 1, (64, 80)).astype(np.float32)
    a = photometric(np.random.default_rng(2), img)
    b = photometric(np.random.default_rng(2), img)
    assert np.array_equal(a, b) and a.dtype == np.float32 and a.min() >= 0 and a.max() <= 1


def test_ground_truth_on_a_hand_built_case() -> None:
    from lab.models.training.superglue import DUSTBIN, IGNORE, ground_truth

    hom = np.array([[1.0, 0, 10.0], [0, 1.0, 0.0], [0, 0, 1.0]])  # shift right by 10 px
    k0 = np.array([[20.0, 20.0], [50.0, 50.0], [80.0, 30.0], [95.0, 60.0], [40.0, 80.0]])
    k1 = np.array(
        [
            [31.0, 20.0],  # k0[0] -> (30, 20): 1 px, match
            [60.0, 54.0],  # k0[1] -> (60, 50): 4 px, ambiguous -> ignored
            [10.0, 10.0],  # near nothing -> dustbin
            [51.0, 80.0],  # k0[4] -> (50, 80): 1 px, match
        ]
    )
    m0, m1 = ground_truth(k0, k1, hom, (100, 100), (100, 100))
    assert m0.tolist() == [0, IGNORE, DUSTBIN, DUSTBIN, 3]  # k0[3] -> (105, 60): outside image 1
    assert m1.tolist() == [0, IGNORE, DUSTBIN, 4]


def test_losses_decrease_on_a_tiny_problem() -> None:
    import torch

    from lab.models.definitions.superglue import SuperGlue, SuperGlueConfig
    from lab.models.definitions.superpoint import SuperPoint, SuperPointConfig
    from lab.models.training import superglue as tsg
    from lab.models.training import superpoint as tsp

    torch.manual_seed(0)
    torch.set_num_threads(2)
    rng = np.random.default_rng(0)
    net = SuperPoint(SuperPointConfig(widths=(8, 8, 16, 16), head_width=16, descriptor_dim=16))
    # detector + descriptor on one fixed batch of pairs of synthetic images
    labelled = [render_shapes(rng, (64, 80)) for _ in range(2)]
    batch = tsp.pair_batch(rng, labelled, 2, augment=False)
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    first = None
    for _ in range(25):
        loss, parts = tsp.joint_loss(net, batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        first = first or parts
    _, last = tsp.joint_loss(net, batch)
    assert last["detector"] < first["detector"] * 0.8
    assert last["descriptor"] < first["descriptor"] * 0.9

    # SuperGlue NLL on one fixed pair with a known assignment
    sg = SuperGlue(SuperGlueConfig(descriptor_dim=16, keypoint_encoder=(8, 16), gnn_layers=1, sinkhorn_iterations=10))
    n = 24
    k0 = torch.rand(1, n, 2) * 60
    perm = torch.randperm(n)
    k1 = k0[:, perm] + 5
    d0 = torch.nn.functional.normalize(torch.randn(1, n, 16), dim=-1)
    d1 = d0[:, perm] + 0.05 * torch.randn(1, n, 16)
    m0 = torch.full((1, n), -1, dtype=torch.int64)
    m0[0, perm[: n - 4]] = torch.arange(n - 4)
    m1 = torch.full((1, n), -1, dtype=torch.int64)
    m1[0, : n - 4] = perm[: n - 4]
    size = torch.tensor([[80.0, 64.0]])
    inputs = {"kpts0": k0, "kpts1": k1, "desc0": d0, "desc1": d1, "size0": size, "size1": size,
              "scores0": torch.rand(1, n), "scores1": torch.rand(1, n)}  # fmt: skip
    opt = torch.optim.Adam(sg.parameters(), lr=1e-3)
    sg.train()
    losses = []
    for _ in range(20):
        loss = tsg.nll_loss(sg.log_assignment(**inputs), m0, m1)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < losses[0] * 0.8


def _tiny(out: Path) -> dict[str, object]:
    from lab.models.training.recipe import train

    return train(
        out, seed=3, magicpoint_steps=2, magicpoint_batch=2, shapes_size=(64, 80), adaptation_images=2,
        adaptation_homographies=3, crop_size=(96, 128), joint_steps=2, joint_batch=1, superglue_steps=2,
        superglue_top_k=64, belt_scenes=1, eval_pairs=2,
    )  # fmt: skip


def test_train_writes_checkpoints_and_is_deterministic(tmp_path: Path) -> None:
    import torch

    s1 = _tiny(tmp_path / "a")
    _tiny(tmp_path / "b")
    for name in ("magicpoint.pt", "superpoint.pt", "superglue.pt"):
        a = torch.load(tmp_path / "a" / name, weights_only=True)
        b = torch.load(tmp_path / "b" / name, weights_only=True)
        # SuperPoint trains with batch norm: the release-layout weights plus the training form.
        extra = set() if name == "superglue.pt" else {"training_state_dict"}
        assert set(a) == {"model", "config", "state_dict", "recipe"} | extra
        if extra:
            from lab.models.definitions.superpoint import SuperPoint

            assert not any(k.startswith("bn.") for k in a["state_dict"])  # loads into the release layout
            assert any(k.startswith("bn.") for k in a["training_state_dict"])
            assert a["state_dict"].keys() == SuperPoint().state_dict().keys()
        assert a["model"] == ("superglue" if name == "superglue.pt" else "superpoint")
        assert a["recipe"]["seed"] == 3 and "torch" in a["recipe"] and "data_sources" in a["recipe"]
        assert a["state_dict"].keys() == b["state_dict"].keys()
        for k in a["state_dict"]:
            assert torch.equal(a["state_dict"][k], b["state_dict"][k]), (name, k)
    lines = [json.loads(x) for x in (tmp_path / "a" / "train-log.jsonl").read_text().splitlines()]
    stages = {x["stage"] for x in lines}
    assert {"magicpoint", "adaptation", "joint", "superglue", "evaluation"} <= stages
    assert all("step" in x and "elapsed_s" in x for x in lines)
    ev = s1["evaluation"]
    assert isinstance(ev, dict) and {"repeatability_3px", "superglue_precision", "superglue_recall"} <= set(ev)
    machine = json.loads((tmp_path / "a" / "summary.json").read_text())["machine"]
    assert machine["torch"] == torch.__version__ and "cpu" in machine and machine["nproc"] >= 1
    # the checkpoints load into the definitions
    from lab.models.training.recipe import load_superglue, load_superpoint

    load_superpoint(tmp_path / "a" / "superpoint.pt")
    load_superglue(tmp_path / "a" / "superglue.pt")

    # the reproduction check used for the shipped weights: identical runs pass, a changed tensor fails
    from lab.models.training.compare import compare_folders, main

    assert all(d.within(0.0) and d.identical == d.tensors > 0 for d in compare_folders(tmp_path / "a", tmp_path / "b"))
    assert main([str(tmp_path / "a"), str(tmp_path / "b")]) == 0
    ck = torch.load(tmp_path / "b" / "superglue.pt", weights_only=True)
    key = next(k for k, v in ck["state_dict"].items() if v.is_floating_point())
    ck["state_dict"][key] = ck["state_dict"][key] + 1e-3
    torch.save(ck, tmp_path / "b" / "superglue.pt")
    diffs = {d.name: d for d in compare_folders(tmp_path / "a", tmp_path / "b")}
    assert diffs["superpoint.pt"].within(0.0) and not diffs["superglue.pt"].within(0.0)
    assert diffs["superglue.pt"].worst == f"state_dict.{key}" and abs(diffs["superglue.pt"].max_abs - 1e-3) < 1e-6
    assert diffs["superglue.pt"].within(2e-3)
    assert main([str(tmp_path / "a"), str(tmp_path / "b")]) == 1
    (tmp_path / "b" / "magicpoint.pt").unlink()
    assert compare_folders(tmp_path / "a", tmp_path / "b")[0].missing


def test_fine_tune_from_init_skips_magicpoint_and_moves_the_weights(tmp_path: Path) -> None:
    import torch

    from lab.models.training.compare import compare_folders
    from lab.models.training.recipe import load_superglue, load_superpoint, train

    _tiny(tmp_path / "base")
    images = tmp_path / "belt"
    images.mkdir()
    rng = np.random.default_rng(0)
    for i in range(3):  # a plant's own folder: any images, read recursively
        (images / f"sub{i}").mkdir()
        img = cv2.GaussianBlur(rng.integers(0, 255, (150, 200), dtype=np.uint8), (5, 5), 0)
        cv2.imwrite(str(images / f"sub{i}" / "frame.png"), img)
    s = train(
        tmp_path / "tuned", seed=4, init=tmp_path / "base", images_dirs=[images], belt_scenes=0, photos=False,
        adaptation_images=2, adaptation_homographies=3, crop_size=(96, 128), joint_steps=2, joint_batch=1,
        superglue_steps=2, superglue_top_k=64, eval_pairs=1,
    )  # fmt: skip
    assert s["stages"] == ["adaptation", "joint", "superglue"]
    assert not (tmp_path / "tuned" / "magicpoint.pt").exists()
    ck = torch.load(tmp_path / "tuned" / "superpoint.pt", weights_only=True)
    assert ck["recipe"]["init"] == str(tmp_path / "base") and ck["recipe"]["data_sources"]["folders"] == [str(images)]
    # same architecture as the base, weights moved by the fine-tuning
    for d in compare_folders(tmp_path / "base", tmp_path / "tuned", ("superpoint.pt", "superglue.pt")):
        assert not d.missing and d.identical < d.tensors, d
    load_superpoint(tmp_path / "tuned" / "superpoint.pt")
    load_superglue(tmp_path / "tuned" / "superglue.pt")


def test_command_parser() -> None:
    from lab.models.training.command import _stages, add_train_parser, run_train

    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers()
    add_train_parser(sub)
    args = parser.parse_args(["train", "--images", "a", "--images", "b", "--stage", "joint", "--joint-steps", "5"])
    assert args.func is run_train and args.images == [Path("a"), Path("b")] and args.joint_steps == 5
    assert _stages("joint", False) == ("magicpoint", "adaptation", "joint")
    assert _stages("superglue", True) == ("superglue",)
