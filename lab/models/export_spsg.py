# mypy: disable-error-code="import-not-found,import-untyped"
"""SuperPoint + SuperGlue checkpoints (trained here by ``gangue train``, or converted by ``gangue models
convert``) -> ``superpoint.onnx``, ``superglue.onnx`` and ``manifest.json`` in one models folder.

Export environment only (torch). Like ``gangue models export`` each graph is checked with ONNX Runtime
against the PyTorch definition before anything is written; a failed check leaves the old files in place.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from appliance.base.errors import GangueError
from appliance.models import EXTRACTOR_INPUTS, EXTRACTOR_OUTPUTS, MANIFEST_FORMAT, MATCHER_OUTPUTS
from lab.models.export import (
    DEFAULT_OPSET,
    EXTRACTOR_IO,
    _require_tooling,
    _save_onnx,
    _test_image,
    _warp,
    export_graph,
    export_info,
    log,
    matcher_outputs,
    model_entry,
    sha256_file,
    without_grad,
    write_manifest,
)

SUPERPOINT_NAME = "superpoint"
SUPERGLUE_NAME = "superglue"
SPSG_MATCHER_INPUTS = ("kpts0", "kpts1", "desc0", "desc1", "size0", "size1", "scores0", "scores1")
DEFAULT_SPSG_TOP_K = 1024


def superpoint_config_from(d: Mapping[str, Any]) -> Any:
    from lab.models.definitions.superpoint import SuperPointConfig

    d = dict(d)
    d["widths"] = tuple(d["widths"])
    return SuperPointConfig(**d)


def superglue_config_from(d: Mapping[str, Any]) -> Any:
    from lab.models.definitions.superglue import SuperGlueConfig

    d = dict(d)
    d["keypoint_encoder"] = tuple(d["keypoint_encoder"])
    return SuperGlueConfig(**d)


def _read(torch: Any, path: Path, model: str) -> dict[str, Any]:
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError as exc:
        raise GangueError(f"{path}: no such checkpoint") from exc
    except Exception as exc:
        raise GangueError(f"{path}: not a readable checkpoint ({exc})") from exc
    if not isinstance(ckpt, dict) or ckpt.get("model") != model or "state_dict" not in ckpt or "config" not in ckpt:
        raise GangueError(
            f"{path}: not a {model} checkpoint of this project (keys model/config/state_dict); "
            "convert a reference checkpoint with gangue models convert"
        )
    return ckpt


def load_networks(
    sp_ckpt: Path, sg_ckpt: Path, top_k: int | None = None, sinkhorn_iterations: int | None = None
) -> Any:
    """(SuperPointExtractor, SuperGlue, sp checkpoint, sg checkpoint), in eval mode."""
    import dataclasses

    torch, _, _ = _require_tooling()
    from lab.models.definitions.superglue import SuperGlue
    from lab.models.definitions.superpoint import SuperPointExtractor

    sp, sg = _read(torch, sp_ckpt, SUPERPOINT_NAME), _read(torch, sg_ckpt, SUPERGLUE_NAME)
    sp_cfg = superpoint_config_from(sp["config"])
    if top_k is not None:
        sp_cfg = dataclasses.replace(sp_cfg, top_k=top_k)
    sg_cfg = superglue_config_from(sg["config"])
    if sinkhorn_iterations is not None:
        sg_cfg = dataclasses.replace(sg_cfg, sinkhorn_iterations=sinkhorn_iterations)
    if sp_cfg.descriptor_dim != sg_cfg.descriptor_dim:
        raise GangueError(
            f"{sg_ckpt}: SuperGlue takes {sg_cfg.descriptor_dim}-D, {sp_ckpt} gives {sp_cfg.descriptor_dim}-D"
        )
    extractor = SuperPointExtractor(sp_cfg).eval()
    extractor.net.load_state_dict(sp["state_dict"], strict=True)
    glue = SuperGlue(sg_cfg).eval()
    glue.load_state_dict(sg["state_dict"], strict=True)
    return extractor, glue, sp, sg


@without_grad
def export_spsg(
    sp_ckpt: Path,
    sg_ckpt: Path,
    out_dir: Path,
    *,
    top_k: int = DEFAULT_SPSG_TOP_K,
    sinkhorn_iterations: int | None = None,
    opset: int = DEFAULT_OPSET,
    progress: Callable[[str], None] = log.info,
) -> dict[str, Any]:
    """Export both checkpoints to ``out_dir`` (created), check them with ONNX Runtime, write the manifest."""
    torch, onnx, ort = _require_tooling()
    from torch.export import Dim

    if not 16 <= top_k <= 16384:
        raise GangueError(f"--top-k must be in [16, 16384], got {top_k}")
    extractor, glue, sp, sg = load_networks(sp_ckpt, sg_ckpt, top_k, sinkhorn_iterations)
    out_dir.mkdir(parents=True, exist_ok=True)
    dim = extractor.config.descriptor_dim

    progress(f"exporting SuperPoint (top-K {top_k}, {dim}-D, opset {opset})")
    image = torch.from_numpy(np.concatenate([_test_image(480, 640, 1), _test_image(480, 640, 2)]))
    batch = Dim("batch", min=1, max=64)
    sp_dyn = {"image": {0: batch, 2: Dim("height", min=32, max=8192), 3: Dim("width", min=32, max=8192)}}
    sp_onnx = export_graph(torch, onnx, extractor, (image,), EXTRACTOR_INPUTS, EXTRACTOR_OUTPUTS, sp_dyn, opset)

    progress(f"exporting SuperGlue ({glue.config.gnn_layers} self/cross pairs, {glue.config.sinkhorn_iterations} "
             "Sinkhorn iterations, dynamic keypoint counts)")  # fmt: skip
    example = _example(torch, 2, 300, 200, dim)
    n0, n1 = Dim("num_keypoints0", min=2, max=16384), Dim("num_keypoints1", min=2, max=16384)
    sg_dyn = {
        "kpts0": {0: batch, 1: n0}, "kpts1": {0: batch, 1: n1}, "desc0": {0: batch, 1: n0},
        "desc1": {0: batch, 1: n1}, "size0": {0: batch}, "size1": {0: batch}, "scores0": {0: batch, 1: n0},
        "scores1": {0: batch, 1: n1},
    }  # fmt: skip
    sg_onnx = export_graph(torch, onnx, glue, example, SPSG_MATCHER_INPUTS, MATCHER_OUTPUTS, sg_dyn, opset)

    progress("checking the ONNX graphs against PyTorch with ONNX Runtime")
    checks = verify_spsg(torch, ort, extractor, glue, sp_onnx.SerializeToString(), sg_onnx.SerializeToString())
    sp_path, sg_path = out_dir / f"{SUPERPOINT_NAME}.onnx", out_dir / f"{SUPERGLUE_NAME}.onnx"
    _save_onnx(onnx, sp_onnx, sp_path)
    _save_onnx(onnx, sg_onnx, sg_path)
    common = export_info(torch, onnx, ort, opset)

    def source(path: Path, ckpt: Mapping[str, Any]) -> dict[str, Any]:
        return {"checkpoint": path.name, "checkpoint_sha256": sha256_file(path), "recipe": ckpt.get("recipe", {})}

    sp_export = {
        **common,
        "architecture": extractor.config.to_dict(),
        "top_k": top_k,
        "descriptor_sampling": "bilinear (as the reference), in the graph",
        "input_layout": "NCHW, 1 channel: grey = mean of the colour channels, float32 in [0, 1]",
        "dynamic_axes": {"image": {"0": "batch", "2": "height", "3": "width"}},
        "min_image_size": [32, 32],
        "resize": "none: cropped inside the graph to the multiple of 8 below (keypoints in input pixels)",
        "check": checks[SUPERPOINT_NAME],
    }
    sp_outputs = {
        "keypoints": f"float32 [batch, {top_k}, 2] (x, y) input pixels, best first; 0 where padded",
        "scores": f"float32 [batch, {top_k}] in (threshold, 1]; -1 where padded (valid: score > 0)",
        "descriptors": f"float32 [batch, {top_k}, {dim}] L2-normalised; 0 where padded",
    }
    sg_export = {
        **common,
        "architecture": glue.config.to_dict(),
        "keypoint_count": "dynamic on both sides (pass only valid keypoints)",
        "match_filter": "mutual nearest neighbour in the graph; score threshold applied by the runtime",
        "check": checks[SUPERGLUE_NAME],
    }
    sg_inputs = {
        "kpts0": "float32 [batch, M, 2] (x, y) pixels of image 0",
        "kpts1": "float32 [batch, N, 2] (x, y) pixels of image 1",
        "desc0": f"float32 [batch, M, {dim}] SuperPoint descriptors",
        "desc1": f"float32 [batch, N, {dim}] SuperPoint descriptors",
        "size0": "float32 [batch, 2] image 0 (width, height)",
        "size1": "float32 [batch, 2] image 1 (width, height)",
        "scores0": "float32 [batch, M] SuperPoint scores",
        "scores1": "float32 [batch, N] SuperPoint scores",
    }
    manifest: dict[str, Any] = {
        "format": MANIFEST_FORMAT,
        "created_by": "gangue models export-spsg",
        "models": {
            SUPERPOINT_NAME: model_entry(
                "extractor", sp_path, source(sp_ckpt, sp), sp_export, EXTRACTOR_IO, sp_outputs
            ),
            SUPERGLUE_NAME: model_entry(
                "matcher", sg_path, source(sg_ckpt, sg), sg_export, sg_inputs, matcher_outputs("probability")
            ),
        },
    }
    write_manifest(out_dir, manifest)
    progress(f"wrote {sp_path} ({sp_path.stat().st_size} B), {sg_path} ({sg_path.stat().st_size} B)")
    return manifest


def _example(torch: Any, b: int, m: int, n: int, dim: int, seed: int = 0) -> tuple[Any, ...]:
    g = torch.Generator().manual_seed(seed)
    size = torch.tensor([[640.0, 480.0]]).repeat(b, 1)

    def kpts(k: int) -> Any:
        return torch.rand(b, k, 2, generator=g) * size[:, None] * 0.999

    def desc(k: int) -> Any:
        return torch.nn.functional.normalize(torch.randn(b, k, dim, generator=g), dim=-1)

    def scores(k: int) -> Any:
        return torch.rand(b, k, generator=g)

    return kpts(m), kpts(n), desc(m), desc(n), size, size.clone(), scores(m), scores(n)


def verify_spsg(torch: Any, ort: Any, extractor: Any, glue: Any, sp_bytes: bytes, sg_bytes: bytes) -> dict[str, Any]:
    """ONNX Runtime vs PyTorch on test images (three sizes) and a warped test pair; raise on a mismatch."""
    so = ort.SessionOptions()
    so.intra_op_num_threads = 2
    s_sp = ort.InferenceSession(sp_bytes, so, providers=["CPUExecutionProvider"])
    s_sg = ort.InferenceSession(sg_bytes, so, providers=["CPUExecutionProvider"])
    worst_px, worst_cos, n_valid, feats = 0.0, 1.0, 0, []
    hmat = np.array([[0.9, -0.2, 60.0], [0.2, 0.9, -20.0], [1e-4, 0.0, 1.0]])
    base = _test_image(360, 455, 7)
    for img in (base, _warp(base, hmat), _test_image(100, 77, 8)):
        k, s, d = (t.numpy() for t in extractor(torch.from_numpy(img)))
        ko, so_, do = s_sp.run(None, {"image": img})
        v, vo = s[0] > 0, so_[0] > 0
        a = {tuple(p): i for i, p in enumerate(np.round(k[0][v], 3).tolist())}
        b = {tuple(p): i for i, p in enumerate(np.round(ko[0][vo], 3).tolist())}
        common = set(a) & set(b)
        # Ties at the top-K boundary may order differently; everything else must agree.
        if len(common) < 0.99 * max(len(a), len(b)):
            raise GangueError(f"SuperPoint export check: only {len(common)} of {len(a)}/{len(b)} keypoints agree")
        ia, ib = [a[c] for c in common], [b[c] for c in common]
        if common:
            worst_cos = min(worst_cos, float((d[0][v][ia] * do[0][vo][ib]).sum(-1).min()))
            worst_px = max(worst_px, float(np.abs(k[0][v][ia] - ko[0][vo][ib]).max()))
        n_valid += int(v.sum())
        feats.append((ko[0][vo], so_[0][vo], do[0][vo], img.shape[-1], img.shape[-2]))
    if worst_cos < 0.999:
        raise GangueError(f"SuperPoint export check: descriptor cosine {worst_cos:.5f} < 0.999")
    (k0, s0, d0, w0, h0), (k1, s1, d1, w1, h1) = feats[0], feats[1]
    top = 512
    inputs = [
        k0[None, :top], k1[None, :top], d0[None, :top], d1[None, :top], np.array([[w0, h0]], np.float32),
        np.array([[w1, h1]], np.float32), s0[None, :top], s1[None, :top],
    ]  # fmt: skip
    inputs = [np.ascontiguousarray(x, np.float32) for x in inputs]
    tm, ts = (t.numpy() for t in glue(*(torch.from_numpy(x) for x in inputs)))
    om, os_ = s_sg.run(None, dict(zip(SPSG_MATCHER_INPUTS, inputs, strict=True)))
    th = glue.config.match_threshold
    pt = {(i, int(j)) for i, j in enumerate(tm[0]) if j >= 0 and ts[0][i] > th}
    ox = {(i, int(j)) for i, j in enumerate(om[0]) if j >= 0 and os_[0][i] > th}
    agree = len(pt & ox) / len(pt | ox) if pt | ox else 1.0
    same_index = float(np.mean(tm[0] == om[0]))  # mutual matches before the threshold
    score_diff = float(np.abs(ts - os_).max())
    if agree < 0.98 or same_index < 0.98 or score_diff > 1e-3:
        raise GangueError(f"SuperGlue export check: {len(pt)} vs {len(ox)} matches, {agree:.3f} agree, "
                          f"score diff {score_diff:.2e}")  # fmt: skip
    return {
        SUPERPOINT_NAME: {
            "keypoints": n_valid,
            "max_keypoint_diff_px": round(worst_px, 4),
            "min_descriptor_cos": round(worst_cos, 6),
        },
        SUPERGLUE_NAME: {
            "matches": len(pt),
            "match_set_agreement": round(agree, 4),
            "mutual_index_agreement": round(same_index, 4),
            "max_score_diff": score_diff,
        },
    }
