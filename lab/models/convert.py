# mypy: disable-error-code="import-not-found,import-untyped"
"""Bring your own SuperPoint/SuperGlue weights: check a checkpoint of the reference releases' layout and
turn it into the project's checkpoint format (then ``export_spsg`` writes the ONNX files).

The reference weights (Magic Leap's ``superpoint_v1.pth``, ``superglue_indoor.pth``/``superglue_outdoor.pth``)
are licensed for non-commercial research only: we ship none of them, and nothing derived from them. A plant
that holds a licence converts its own copy with ``gangue models convert``; the result stays on its machines.

Accepted layouts: the bare state dict of the reference ``SuperPoint``/``SuperGlue`` modules; the same under
``module.`` (DataParallel) or ``superpoint.``/``superglue.`` (the reference ``Matching`` wrapper); a dict with
the state dict under ``state_dict``, ``model`` or ``model_state_dict``. The configuration (widths, descriptor
size, keypoint-encoder widths, GNN depth) is read from the tensor shapes; every tensor is checked against
it, and a missing or unexpected key is an error naming the key.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from appliance.base.errors import GangueError
from appliance.base.files import sha256_file

SUPERPOINT_CONVS = ("conv1a", "conv1b", "conv2a", "conv2b", "conv3a", "conv3b", "conv4a", "conv4b")
SUPERPOINT_HEADS = ("convPa", "convPb", "convDa", "convDb")
_NESTED_KEYS = ("state_dict", "model_state_dict", "model")


class ConversionError(GangueError):
    """A checkpoint that is not of the expected layout; the message names the file and the key."""


def load_checkpoint(path: Path) -> dict[str, Any]:
    import torch

    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError as exc:
        raise ConversionError(f"{path}: no such file") from exc
    except Exception as exc:  # torch raises pickle/zip errors of several kinds
        raise ConversionError(f"{path}: not a readable PyTorch checkpoint ({exc})") from exc
    if not isinstance(obj, Mapping):
        raise ConversionError(f"{path}: expected a state dict (a mapping of tensors), got {type(obj).__name__}")
    return dict(obj)


def _unwrap(sd: Mapping[str, Any], prefixes: tuple[str, ...]) -> dict[str, Any]:
    for key in _NESTED_KEYS:
        if key in sd and isinstance(sd[key], Mapping):
            sd = sd[key]
            break
    out = dict(sd)
    for prefix in ("module.", *prefixes):
        if out and all(k.startswith(prefix) for k in out):
            out = {k[len(prefix) :]: v for k, v in out.items()}
        elif any(k.startswith(prefix) for k in out):  # a combined Matching checkpoint: keep our half
            out = {k[len(prefix) :]: v for k, v in out.items() if k.startswith(prefix)}
    return out


def _check_keys(name: str, sd: Mapping[str, Any], expected: Mapping[str, Any]) -> None:
    missing = sorted(set(expected) - set(sd))
    unexpected = sorted(set(sd) - set(expected))
    if missing or unexpected:
        parts = []
        if missing:
            parts.append(f"missing {', '.join(missing[:8])}{' ...' if len(missing) > 8 else ''}")
        if unexpected:
            parts.append(f"unexpected {', '.join(unexpected[:8])}{' ...' if len(unexpected) > 8 else ''}")
        raise ConversionError(f"{name}: not the reference layout: {'; '.join(parts)}")
    for key, ref in expected.items():
        got = tuple(sd[key].shape)
        if got != tuple(ref.shape):
            raise ConversionError(f"{name}: {key} has shape {got}, the layout needs {tuple(ref.shape)}")


def superpoint_state_dict(sd: Mapping[str, Any], name: str = "superpoint checkpoint") -> tuple[Any, dict[str, Any]]:
    """(SuperPointConfig, state dict) from a reference-layout SuperPoint state dict; ConversionError if it is not."""
    from lab.models.definitions.superpoint import SuperPoint, SuperPointConfig

    sd = _unwrap(sd, ("superpoint.",))
    try:
        widths = tuple(int(sd[f"conv{i}b.weight"].shape[0]) for i in (1, 2, 3, 4))
        head = int(sd["convPa.weight"].shape[0])
        dim = int(sd["convDb.weight"].shape[0])
    except (KeyError, AttributeError, IndexError) as exc:
        raise ConversionError(f"{name}: not a SuperPoint state dict (no {exc} tensor)") from exc
    if tuple(sd["convPb.weight"].shape[:1]) != (65,):
        raise ConversionError(f"{name}: convPb.weight has {sd['convPb.weight'].shape[0]} outputs, SuperPoint has 65")
    config = SuperPointConfig(widths=widths, head_width=head, descriptor_dim=dim)  # type: ignore[arg-type]
    _check_keys(name, sd, SuperPoint(config).state_dict())
    return config, {k: v.float() for k, v in sd.items()}


def superglue_state_dict(sd: Mapping[str, Any], name: str = "superglue checkpoint") -> tuple[Any, dict[str, Any]]:
    """(SuperGlueConfig, state dict) from a reference-layout SuperGlue state dict; ConversionError if it is not."""
    from lab.models.definitions.superglue import SuperGlue, SuperGlueConfig

    sd = _unwrap(sd, ("superglue.",))
    enc = sorted((int(m.group(1)), v) for k, v in sd.items() if (m := re.fullmatch(r"kenc\.encoder\.(\d+)\.weight", k)))
    convs = [v for _, v in enc if getattr(v, "ndim", 0) == 3]  # Conv1d weights (BatchNorm weights are 1-D)
    layers = {int(m.group(1)) for k in sd if (m := re.match(r"gnn\.layers\.(\d+)\.", k))}
    if len(convs) < 2 or not layers or "final_proj.weight" not in sd or "bin_score" not in sd:
        raise ConversionError(f"{name}: not a SuperGlue state dict (kenc.encoder, gnn.layers, final_proj, bin_score)")
    if int(convs[0].shape[1]) != 3:
        raise ConversionError(f"{name}: kenc.encoder.0.weight takes {convs[0].shape[1]} inputs, SuperGlue takes 3")
    dim = int(sd["final_proj.weight"].shape[0])
    if len(layers) % 2 or sorted(layers) != list(range(len(layers))):
        raise ConversionError(
            f"{name}: gnn.layers {sorted(layers)}: expected an even count of self/cross layers 0..N-1"
        )
    # The head count is not in the tensors; every released SuperGlue uses 4 (the paper's).
    config = SuperGlueConfig(
        descriptor_dim=dim,
        keypoint_encoder=tuple(int(c.shape[0]) for c in convs[:-1]),
        gnn_layers=len(layers) // 2,
    )
    _check_keys(name, sd, SuperGlue(config).state_dict())
    return config, {k: (v.float() if v.is_floating_point() else v) for k, v in sd.items()}


def convert_checkpoints(superpoint: Path, superglue: Path, out_dir: Path) -> tuple[Path, Path]:
    """Check both reference checkpoints and write them as the project's ``superpoint.pt``/``superglue.pt``
    (configuration + state dict + provenance) in ``out_dir``; return the two paths."""
    import torch

    sp_cfg, sp = superpoint_state_dict(load_checkpoint(superpoint), str(superpoint))
    sg_cfg, sg = superglue_state_dict(load_checkpoint(superglue), str(superglue))
    if sp_cfg.descriptor_dim != sg_cfg.descriptor_dim:
        raise ConversionError(
            f"{superglue}: SuperGlue takes {sg_cfg.descriptor_dim}-D descriptors, "
            f"{superpoint} gives {sp_cfg.descriptor_dim}-D"
        )
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for model, cfg, sd, src in (("superpoint", sp_cfg, sp, superpoint), ("superglue", sg_cfg, sg, superglue)):
        provenance = {"converted_from": src.name, "source_sha256": sha256_file(src), "licence": "user-supplied"}
        path = out_dir / f"{model}.pt"
        torch.save({"model": model, "config": cfg.to_dict(), "state_dict": sd, "recipe": provenance}, path)
        paths.append(path)
    return paths[0], paths[1]
