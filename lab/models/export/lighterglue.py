# mypy: disable-error-code="import-not-found,import-untyped"
"""The LighterGlue graphs of ``gangue models export``: the published network (all layers), the same stopped
after fewer layers (``lighterglue-d<N>``, each with its own trained match head) and the fine-tuned checkpoints
of ``gangue models finetune`` (``lighterglue-belt-d<N>``); their parity check and manifest entries."""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from appliance.base.errors import GangueError
from appliance.base.files import sha256_file
from appliance.models import (
    FINETUNED_DIR,
    FINETUNED_PREFIX,
    MATCHER_INPUTS,
    MATCHER_NAME,
    MATCHER_OUTPUTS,
    depth_name,
    finetuned_name,
)
from lab.models.export.common import (
    example_pair,
    export_graph,
    matcher_export,
    matcher_outputs,
    model_entry,
    session,
)

N_LAYERS = 6  # LighterGlue's layers (definitions.lighterglue.N_LAYERS; not imported here: that module needs torch)
CHECK_SCORE = 0.1  # the parity check compares the matches above this score

MATCHER_IO = {
    "kpts0": "float32 [batch, M, 2] (x, y) pixels of image 0, inside size0",
    "kpts1": "float32 [batch, N, 2] (x, y) pixels of image 1, inside size1",
    "desc0": "float32 [batch, M, 64] XFeat descriptors",
    "desc1": "float32 [batch, N, 64] XFeat descriptors",
    "size0": "float32 [batch, 2] image 0 (width, height)",
    "size1": "float32 [batch, 2] image 1 (width, height)",
}
DYNAMIC_AXES = {
    "kpts0": {"0": "batch", "1": "num_keypoints0"},
    "kpts1": {"0": "batch", "1": "num_keypoints1"},
    "desc0": {"0": "batch", "1": "num_keypoints0"},
    "desc1": {"0": "batch", "1": "num_keypoints1"},
    "size0": {"0": "batch"},
    "size1": {"0": "batch"},
}


@dataclass
class MatcherGraph:
    """One exported matcher: its manifest name, the PyTorch module, the ONNX model, the layers it runs and,
    for a fine-tuned one, its checkpoint and that checkpoint's summary."""

    name: str
    model: Any
    graph: Any
    layers: int
    checkpoint: Path | None = None
    summary: Mapping[str, Any] | None = None


def check_depths(matcher_depths: Iterable[int]) -> list[int]:
    """The shallow depths to export, deepest first; GangueError for one outside [1, N_LAYERS - 1]."""
    given = list(matcher_depths)
    depths = sorted(set(given), reverse=True)
    if any(not 1 <= d < N_LAYERS for d in depths):
        raise GangueError(
            f"--matcher-depths must be in [1, {N_LAYERS - 1}] (all {N_LAYERS} layers are always exported), got {given}"
        )
    return depths


def finetuned_checkpoints(folder: Path = FINETUNED_DIR) -> list[Path]:
    """The fine-tuned matcher checkpoints in ``folder`` (those with a ``.json`` summary beside them), by name."""
    return sorted(p for p in folder.glob(f"{FINETUNED_PREFIX}*.pt") if p.with_suffix(".json").is_file())


def finetuned_summary(path: Path) -> dict[str, Any]:
    """The checkpoint's summary, after checking that it describes this file (sha256) and names a depth."""
    summary_path = path.with_suffix(".json")
    try:
        summary = json.loads(summary_path.read_text())
        depth = int(summary["settings"]["depth"])
        expected = str(summary["checkpoint_sha256"])
    except FileNotFoundError as exc:
        raise GangueError(f"{path}: no summary {summary_path} beside it (written by gangue models finetune)") from exc
    except (ValueError, KeyError, TypeError) as exc:
        raise GangueError(f"{summary_path}: not a gangue models finetune summary ({exc!r})") from exc
    if not path.is_file():
        raise GangueError(f"{path}: fine-tuned checkpoint not found")
    if sha256_file(path) != expected:
        raise GangueError(f"{path}: sha256 differs from the one its summary {summary_path.name} records")
    if path.stem != finetuned_name(depth):
        raise GangueError(f"{path}: its summary says depth {depth}, so the file must be {finetuned_name(depth)}.pt")
    return dict(summary)


def load_published(torch: Any, weights: Path) -> tuple[Any, list[str]]:
    """The published LighterGlue (eval mode) and the keys of ``weights`` it does not use."""
    from lab.models.definitions.lighterglue import LighterGlue

    glue = LighterGlue().eval()
    dropped = glue.load_reference_state_dict(torch.load(weights, map_location="cpu", weights_only=True))
    return glue, dropped


def export_matchers(
    torch: Any,
    onnx: Any,
    glue: Any,
    depths: Iterable[int],
    finetuned: Mapping[Path, Mapping[str, Any]],
    opset: int,
    progress: Callable[[str], None],
) -> list[MatcherGraph]:
    """The published ``glue``, the same stopped after each of ``depths`` layers and each fine-tuned checkpoint
    (with its summary), exported with dynamic keypoint counts; in that order."""
    from torch.export import Dim

    from lab.models.definitions.lighterglue import LighterGlue

    progress("exporting LighterGlue (dynamic keypoint counts)")
    example = example_pair(torch, 2, 300, 200, 64)
    batch = Dim("batch", min=1, max=64)
    n0 = Dim("num_keypoints0", min=1, max=16384)
    n1 = Dim("num_keypoints1", min=1, max=16384)
    dynamic = {
        "kpts0": {0: batch, 1: n0},
        "kpts1": {0: batch, 1: n1},
        "desc0": {0: batch, 1: n0},
        "desc1": {0: batch, 1: n1},
        "size0": {0: batch},
        "size1": {0: batch},
    }

    def graph(model: Any) -> Any:
        return export_graph(torch, onnx, model, example, MATCHER_INPUTS, MATCHER_OUTPUTS, dynamic, opset)

    out = [MatcherGraph(MATCHER_NAME, glue, graph(glue), N_LAYERS)]
    for depth in depths:
        progress(f"exporting LighterGlue stopped after layer {depth}")
        g = LighterGlue(depth=depth).eval()
        g.load_state_dict(glue.state_dict())
        out.append(MatcherGraph(depth_name(depth), g, graph(g), depth))
    for path, summary in finetuned.items():
        depth = int(summary["settings"]["depth"])
        progress(f"exporting the fine-tuned {path.stem} ({depth} layers) from {path}")
        g = LighterGlue(depth=depth)
        g.load_state_dict(torch.load(path, map_location="cpu", weights_only=True), strict=True)
        g.eval()
        out.append(MatcherGraph(path.stem, g, graph(g), depth, path, summary))
    return out


def check_matchers(torch: Any, ort: Any, inputs: list[np.ndarray], matchers: Iterable[MatcherGraph]) -> dict[str, Any]:
    """ONNX Runtime vs PyTorch on the test pair ``inputs`` (:func:`common.pair_inputs`): the match sets above
    CHECK_SCORE must agree to 98 % (and hold 20 matches); raise GangueError otherwise. The check's manifest
    record per matcher name."""
    checks: dict[str, Any] = {}
    for m in matchers:
        ses = session(ort, m.graph.SerializeToString())
        tm, ts = (t.numpy() for t in m.model(*(torch.from_numpy(x) for x in inputs)))
        om, os_ = ses.run(None, dict(zip(MATCHER_INPUTS, inputs, strict=True)))
        pt = {(i, int(j)) for i, j in enumerate(tm[0]) if j >= 0 and ts[0][i] > CHECK_SCORE}
        ox = {(i, int(j)) for i, j in enumerate(om[0]) if j >= 0 and os_[0][i] > CHECK_SCORE}
        agree = len(pt & ox) / max(len(pt | ox), 1)
        if agree < 0.98 or len(pt) < 20:
            raise GangueError(f"{m.name} export check: {len(pt)} vs {len(ox)} matches, {agree:.3f} agree")
        checks[m.name] = {
            "matches": len(pt),
            "match_set_agreement": round(agree, 4),
            "max_score_diff": round(float(np.abs(ts - os_).max()), 6),
        }
    return checks


def matcher_entries(
    matchers: Iterable[MatcherGraph],
    paths: Mapping[str, Path],
    source: Mapping[str, Any],
    dropped: list[str],
    info: Mapping[str, Any],
    checks: Mapping[str, Any],
    out_dir: Path,
) -> dict[str, Any]:
    """The manifest entries of ``matchers`` (written to ``paths``); ``source``: the published weights' record
    (``dropped``: the keys they hold that the network does not use); ``info``: :func:`common.export_info`."""
    published = {**source, "weights_keys_used": "matcher.*", "weights_keys_dropped": dropped}
    model = {
        "architecture": {"input_dim": 64, "descriptor_dim": 96, "n_layers": N_LAYERS, "num_heads": 1},
        "layers_run": N_LAYERS,
        "adaptive_depth": False,
        "point_pruning": False,
    }
    full = matcher_export(
        info,
        model,
        keypoint_count="dynamic on both sides (no fixed K baked in; pass only valid keypoints)",
        dynamic_axes=DYNAMIC_AXES,
        check=checks[MATCHER_NAME],
    )
    entries: dict[str, Any] = {}
    for m in matchers:
        src: Mapping[str, Any] = published
        export = {**full, "layers_run": m.layers, "check": checks[m.name]}
        if m.summary is not None and m.checkpoint is not None:
            src = {**published, "fine_tuned": _fine_tuned(m.checkpoint, m.summary, out_dir)}
            export["match_head"] = f"the head after layer {m.layers}, fine-tuned with the layers it reads"
        elif m.name != MATCHER_NAME:
            export["match_head"] = (
                f"the checkpoint's head after layer {m.layers} (LightGlue trains one after every layer)"
            )
        entries[m.name] = model_entry("matcher", paths[m.name], src, export, MATCHER_IO, matcher_outputs("confidence"))
    return entries


def _fine_tuned(checkpoint: Path, summary: Mapping[str, Any], out_dir: Path) -> dict[str, Any]:
    """The ``fine_tuned`` record of a fine-tuned matcher's source: the run its summary describes."""
    return {
        "by": "gangue models finetune",
        "checkpoint": _relative(checkpoint, out_dir),
        "checkpoint_sha256": summary["checkpoint_sha256"],
        "settings": summary["settings"],
        "data": summary["data"],
        "held_out_before": summary["held_out_before"],
        "held_out_after": summary["held_out_after"],
        # A run that went on from another fine-tuned checkpoint (--init) names it by sha256.
        **({"init_checkpoint": summary["init_checkpoint"]} if summary.get("init_checkpoint") else {}),
    }


def _relative(path: Path, root: Path) -> str:
    try:
        return str(path.resolve().relative_to(root.resolve()))
    except ValueError:
        return str(path)
