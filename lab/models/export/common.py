# mypy: disable-error-code="import-not-found,import-untyped"
"""What every export shares: the tooling, the ONNX export call, the test images and the extractor parity
check, and the manifest (its entries and the file). Torch, onnx and onnxruntime are imported on use."""

from __future__ import annotations

import functools
import json
import logging
import os
import tempfile
import warnings
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, ParamSpec, TypeVar

import numpy as np

from appliance.base.errors import GangueError
from appliance.base.files import sha256_file
from appliance.models import MANIFEST_NAME

log = logging.getLogger("lab.models.export")

DEFAULT_OPSET = 18  # GridSample-free graphs; 18 is read by ONNX Runtime >= 1.14 and TensorRT 8.6+
EXTRACTOR_IO = {"image": "float32 [batch, 1, height, width]"}
MATCH_FILTER = "mutual nearest neighbour in the graph; score threshold applied by the runtime"
CHECK_THREADS = 2  # ONNX Runtime threads of the parity checks


def require_tooling() -> tuple[Any, Any, Any]:
    """(torch, onnx, onnxruntime), or a GangueError that says how to install them."""
    try:
        import onnx
        import onnxruntime
        import torch
    except ImportError as exc:
        raise GangueError(
            f"model export needs the export tooling ({exc.name} is not installed): in a separate virtualenv run "
            "pip install torch==2.13.0 && pip install -e '.[export]' torch==2.13.0"
        ) from exc
    return torch, onnx, onnxruntime


P = ParamSpec("P")
R = TypeVar("R")


def without_grad(fn: Callable[P, R]) -> Callable[P, R]:
    """Run an export with autograd off and give the caller its mode back afterwards (``gangue train``
    and a test session go on training after an export)."""

    @functools.wraps(fn)
    def wrapper(*args: P.args, **kwargs: P.kwargs) -> R:
        torch, _, _ = require_tooling()
        with torch.no_grad():
            return fn(*args, **kwargs)

    return wrapper


# --- the ONNX export call -----------------------------------------------------------------------------------


def image_dynamic_shapes(batch: Any) -> dict[str, Any]:
    """The extractor graphs' dynamic input: batch, height and width."""
    from torch.export import Dim

    return {"image": {0: batch, 2: Dim("height", min=32, max=8192), 3: Dim("width", min=32, max=8192)}}


def export_graph(
    torch: Any,
    onnx: Any,
    model: Any,
    example: tuple[Any, ...],
    input_names: Sequence[str],
    output_names: Sequence[str],
    dynamic_shapes: Mapping[str, Any],
    opset: int,
) -> Any:
    """``model`` exported by the dynamo exporter into one self-contained ONNX model (loaded back)."""
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "model.onnx"
        with warnings.catch_warnings():  # the exporter's informational warnings (axis renaming, deprecations)
            warnings.simplefilter("ignore", UserWarning)
            warnings.simplefilter("ignore", FutureWarning)
            warnings.simplefilter("ignore", DeprecationWarning)
            torch.onnx.export(
                model,
                example,
                str(path),
                input_names=list(input_names),
                output_names=list(output_names),
                dynamic_shapes=dynamic_shapes,
                opset_version=opset,
                dynamo=True,
                external_data=False,
                verbose=False,
            )
        return onnx.load(str(path))


def save_onnx(onnx: Any, model: Any, path: Path) -> None:
    """Write ``model`` to ``path`` (replaced atomically) without the exporter's per-node metadata (stack
    traces with local paths; a third of the file), after onnx's full check."""
    for node in model.graph.node:
        del node.metadata_props[:]
        node.doc_string = ""
    del model.metadata_props[:]
    model.doc_string = ""
    model.producer_name = "gangue models export"
    onnx.checker.check_model(model, full_check=True)
    tmp = path.with_suffix(".onnx.tmp")
    onnx.save_model(model, str(tmp), save_as_external_data=False)
    os.replace(tmp, path)


def example_pair(
    torch: Any, b: int, m: int, n: int, dim: int, *, scores: bool = False, seed: int = 0
) -> tuple[Any, ...]:
    """Matcher example inputs: ``b`` pairs of ``m`` and ``n`` random keypoints in a 640 x 480 image with
    ``dim``-D unit descriptors (and random keypoint scores after them where ``scores``)."""
    g = torch.Generator().manual_seed(seed)
    size = torch.tensor([[640.0, 480.0]]).repeat(b, 1)

    def kpts(k: int) -> Any:
        return torch.rand(b, k, 2, generator=g) * size[:, None] * 0.999

    def desc(k: int) -> Any:
        return torch.nn.functional.normalize(torch.randn(b, k, dim, generator=g), dim=-1)

    pair: tuple[Any, ...] = (kpts(m), kpts(n), desc(m), desc(n), size, size.clone())
    if scores:
        pair += (torch.rand(b, m, generator=g), torch.rand(b, n, generator=g))
    return pair


# --- the parity check ---------------------------------------------------------------------------------------


def texture(h: int, w: int, seed: int) -> np.ndarray:
    """A deterministic grey texture with structure at several scales, (1, 1, h, w) float32 in [0, 1]."""
    import cv2

    rng = np.random.default_rng(seed)
    img = np.zeros((h, w), np.float32)
    for sigma, weight in ((1.0, 0.3), (3.0, 0.5), (9.0, 1.0)):
        noise = rng.standard_normal((h, w)).astype(np.float32)
        img += weight * cv2.GaussianBlur(noise, (0, 0), sigma) * sigma
    img = (img - img.min()) / max(float(img.max() - img.min()), 1e-6)
    return img[None, None]


def example_images() -> Any:
    """The extractors' example input: two 640 x 480 test images, (2, 1, 480, 640) (batch 2: torch.export
    specialises a dimension that is 1 in the example)."""
    import torch

    return torch.from_numpy(np.concatenate([texture(480, 640, 1), texture(480, 640, 2)]))


def check_images() -> tuple[np.ndarray, ...]:
    """The parity check's images: a test image, the same warped by a homography (the matchers' test pair)
    and a small odd-sized one."""
    import cv2

    base = texture(360, 455, 7)
    hmat = np.array([[0.9, -0.2, 60.0], [0.2, 0.9, -20.0], [1e-4, 0.0, 1.0]])
    h, w = base.shape[-2:]
    warped = cv2.warpPerspective(base[0, 0], hmat, (w, h), borderMode=cv2.BORDER_REFLECT)[None, None]
    return base, warped, texture(100, 77, 8)


def session(ort: Any, graph: bytes) -> Any:
    """An ONNX Runtime CPU session of a serialised graph, as the checks run it."""
    so = ort.SessionOptions()
    so.intra_op_num_threads = CHECK_THREADS
    return ort.InferenceSession(graph, so, providers=["CPUExecutionProvider"])


def check_extractor(
    torch: Any, ort: Any, label: str, model: Any, graph: bytes, *, same_count: bool
) -> tuple[dict[str, Any], list[tuple[np.ndarray, ...]]]:
    """ONNX Runtime vs PyTorch on :func:`check_images`: the keypoints found by both (to 1e-3 px) must be 99 %
    and their descriptors agree (cosine >= 0.999); raise GangueError otherwise. ``same_count``: the valid
    keypoint counts must be equal (else ties at the top-K boundary may order differently: 99 % of the larger
    set suffices). Return the check's manifest record and, per image, the ONNX side's valid (keypoints,
    scores, descriptors, width, height)."""
    ses = session(ort, graph)
    worst_px, worst_cos, n_valid = 0.0, 1.0, 0
    feats: list[tuple[np.ndarray, ...]] = []
    for img in check_images():
        k, s, d = (t.numpy() for t in model(torch.from_numpy(img)))
        ko, so, do = ses.run(None, {"image": img})
        v, vo = s[0] > 0, so[0] > 0
        if same_count and v.sum() != vo.sum():
            raise GangueError(f"{label} export check: {v.sum()} keypoints in PyTorch, {vo.sum()} in ONNX Runtime")
        a = {tuple(p): i for i, p in enumerate(np.round(k[0][v], 3).tolist())}
        b = {tuple(p): i for i, p in enumerate(np.round(ko[0][vo], 3).tolist())}
        common = set(a) & set(b)
        if len(common) < 0.99 * (len(a) if same_count else max(len(a), len(b))):
            raise GangueError(f"{label} export check: only {len(common)} of {len(a)}/{len(b)} keypoints agree")
        ia, ib = [a[c] for c in common], [b[c] for c in common]
        if common:
            worst_cos = min(worst_cos, float((d[0][v][ia] * do[0][vo][ib]).sum(-1).min()))
            worst_px = max(worst_px, float(np.abs(k[0][v][ia] - ko[0][vo][ib]).max()))
        n_valid += int(v.sum())
        feats.append((ko[0][vo], so[0][vo], do[0][vo], img.shape[-1], img.shape[-2]))
    if worst_cos < 0.999:
        raise GangueError(f"{label} export check: descriptor cosine {worst_cos:.5f} < 0.999")
    record: dict[str, Any] = {
        "keypoints": n_valid,
        "max_keypoint_diff_px": round(worst_px, 4),
        "min_descriptor_cos": round(worst_cos, 6),
    }
    return record, feats


def pair_inputs(feats: Sequence[tuple[np.ndarray, ...]], *, scores: bool = False, top: int = 512) -> list[np.ndarray]:
    """The matchers' check input from the first two images of :func:`check_extractor`: the best ``top``
    keypoints of each (float32, contiguous), in the graphs' input order."""
    (k0, s0, d0, w0, h0), (k1, s1, d1, w1, h1) = feats[0], feats[1]
    inputs = [
        k0[None, :top], k1[None, :top], d0[None, :top], d1[None, :top], np.array([[w0, h0]], np.float32),
        np.array([[w1, h1]], np.float32),
    ]  # fmt: skip
    if scores:
        inputs += [s0[None, :top], s1[None, :top]]
    return [np.ascontiguousarray(x, np.float32) for x in inputs]


# --- the manifest -------------------------------------------------------------------------------------------


def export_info(torch: Any, onnx: Any, ort: Any, opset: int) -> dict[str, Any]:
    """What every manifest entry records about how its graph was made and checked."""
    return {
        "exporter": "torch.onnx.export(dynamo=True)",
        "opset": opset,
        "torch": torch.__version__,
        "onnx": onnx.__version__,
        "checked_with_onnxruntime": ort.__version__,
        "dtype": "float32",
    }


def extractor_export(
    info: Mapping[str, Any], model: Mapping[str, Any], *, sampling: str, resize: str, check: Mapping[str, Any]
) -> dict[str, Any]:
    """An extractor entry's ``export``: ``info`` (:func:`export_info`), the model's own fields, then the
    input contract every extractor graph shares and the parity ``check``."""
    return {
        **info,
        **model,
        "descriptor_sampling": sampling,
        "input_layout": "NCHW, 1 channel: grey = mean of the colour channels, float32 in [0, 1]",
        "dynamic_axes": {"image": {"0": "batch", "2": "height", "3": "width"}},
        "min_image_size": [32, 32],
        "resize": resize,
        "check": dict(check),
    }


def extractor_outputs(top_k: int, dim: int, score_range: str) -> dict[str, str]:
    """The output contract of an extractor graph with ``top_k`` keypoints and ``dim``-D descriptors."""
    return {
        "keypoints": f"float32 [batch, {top_k}, 2] (x, y) input pixels, best first; 0 where padded",
        "scores": f"float32 [batch, {top_k}] in {score_range}; -1 where padded (valid: score > 0)",
        "descriptors": f"float32 [batch, {top_k}, {dim}] L2-normalised; 0 where padded",
    }


def matcher_export(
    info: Mapping[str, Any],
    model: Mapping[str, Any],
    *,
    keypoint_count: str,
    check: Mapping[str, Any],
    dynamic_axes: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """A matcher entry's ``export``: ``info`` (:func:`export_info`), the model's own fields, the keypoint
    contract, the match filter and the parity ``check``."""
    return {
        **info,
        **model,
        "keypoint_count": keypoint_count,
        **({"dynamic_axes": dict(dynamic_axes)} if dynamic_axes is not None else {}),
        "match_filter": MATCH_FILTER,
        "check": dict(check),
    }


def matcher_outputs(score: str) -> dict[str, str]:
    """The matcher graphs' outputs (one contract for LighterGlue and SuperGlue); ``score``: what mscores0 is."""
    return {
        "matches0": "int64 [batch, M] index in image 1 of the mutual match, -1 if none",
        "mscores0": f"float32 [batch, M] match {score} in [0, 1], 0 if none",
    }


def model_entry(
    role: str,
    path: Path,
    source: Mapping[str, Any],
    export: Mapping[str, Any],
    inputs: Mapping[str, str],
    outputs: Mapping[str, str],
) -> dict[str, Any]:
    """One model's manifest entry: its role, the written file (sha256, size) and where it came from."""
    return {
        "role": role,
        "file": path.name,
        "sha256": sha256_file(path),
        "size_bytes": path.stat().st_size,
        "source": dict(source),
        "export": dict(export),
        "inputs": dict(inputs),
        "outputs": dict(outputs),
    }


def write_manifest(out_dir: Path, manifest: Mapping[str, Any]) -> None:
    """``manifest.json`` replaced atomically: a reader sees the old one or the new one, never half of one."""
    tmp = out_dir / (MANIFEST_NAME + ".tmp")
    tmp.write_text(json.dumps(manifest, indent=2) + "\n", encoding="utf-8")
    os.replace(tmp, out_dir / MANIFEST_NAME)
