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
from appliance.base.files import sha256_file
from appliance.models import (
    EXTRACTOR_INPUTS,
    EXTRACTOR_OUTPUTS,
    MANIFEST_FORMAT,
    MATCHER_INPUTS,
    MATCHER_OUTPUTS,
    MATCHER_SCORE_INPUTS,
)
from lab.models.export.common import (
    DEFAULT_OPSET,
    EXTRACTOR_IO,
    check_extractor,
    example_images,
    example_pair,
    export_graph,
    export_info,
    extractor_export,
    extractor_outputs,
    image_dynamic_shapes,
    log,
    matcher_export,
    matcher_outputs,
    model_entry,
    pair_inputs,
    require_tooling,
    save_onnx,
    session,
    without_grad,
    write_manifest,
)

SUPERPOINT_NAME = "superpoint"
SUPERGLUE_NAME = "superglue"
SPSG_MATCHER_INPUTS = (*MATCHER_INPUTS, *MATCHER_SCORE_INPUTS)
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

    torch, _, _ = require_tooling()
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
    torch, onnx, ort = require_tooling()
    from torch.export import Dim

    if not 16 <= top_k <= 16384:
        raise GangueError(f"--top-k must be in [16, 16384], got {top_k}")
    extractor, glue, sp, sg = load_networks(sp_ckpt, sg_ckpt, top_k, sinkhorn_iterations)
    out_dir.mkdir(parents=True, exist_ok=True)
    dim = extractor.config.descriptor_dim

    progress(f"exporting SuperPoint (top-K {top_k}, {dim}-D, opset {opset})")
    batch = Dim("batch", min=1, max=64)
    sp_onnx = export_graph(
        torch, onnx, extractor, (example_images(),), EXTRACTOR_INPUTS, EXTRACTOR_OUTPUTS,
        image_dynamic_shapes(batch), opset,
    )  # fmt: skip

    progress(f"exporting SuperGlue ({glue.config.gnn_layers} self/cross pairs, {glue.config.sinkhorn_iterations} "
             "Sinkhorn iterations, dynamic keypoint counts)")  # fmt: skip
    example = example_pair(torch, 2, 300, 200, dim, scores=True)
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
    save_onnx(onnx, sp_onnx, sp_path)
    save_onnx(onnx, sg_onnx, sg_path)
    info = export_info(torch, onnx, ort, opset)

    def source(path: Path, ckpt: Mapping[str, Any]) -> dict[str, Any]:
        return {"checkpoint": path.name, "checkpoint_sha256": sha256_file(path), "recipe": ckpt.get("recipe", {})}

    sp_export = extractor_export(
        info,
        {"architecture": extractor.config.to_dict(), "top_k": top_k},
        sampling="bilinear (as the reference), in the graph",
        resize="none: cropped inside the graph to the multiple of 8 below (keypoints in input pixels)",
        check=checks[SUPERPOINT_NAME],
    )
    sg_export = matcher_export(
        info,
        {"architecture": glue.config.to_dict()},
        keypoint_count="dynamic on both sides (pass only valid keypoints)",
        check=checks[SUPERGLUE_NAME],
    )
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
    sp_outputs = extractor_outputs(top_k, dim, "(threshold, 1]")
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


def verify_spsg(torch: Any, ort: Any, extractor: Any, glue: Any, sp_bytes: bytes, sg_bytes: bytes) -> dict[str, Any]:
    """ONNX Runtime vs PyTorch on test images (three sizes) and a warped test pair; raise on a mismatch."""
    sp_check, feats = check_extractor(torch, ort, "SuperPoint", extractor, sp_bytes, same_count=False)
    inputs = pair_inputs(feats, scores=True)
    tm, ts = (t.numpy() for t in glue(*(torch.from_numpy(x) for x in inputs)))
    om, os_ = session(ort, sg_bytes).run(None, dict(zip(SPSG_MATCHER_INPUTS, inputs, strict=True)))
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
        SUPERPOINT_NAME: sp_check,
        SUPERGLUE_NAME: {
            "matches": len(pt),
            "match_set_agreement": round(agree, 4),
            "mutual_index_agreement": round(same_index, 4),
            "max_score_diff": score_diff,
        },
    }
