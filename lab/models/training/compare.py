# mypy: disable-error-code="import-not-found,import-untyped,misc,no-any-return"
"""Compare two training folders tensor by tensor: does a re-run of ``gangue train`` reproduce the shipped weights?

``python -m lab.models.training.compare models/superpoint-superglue/training /tmp/repro`` prints, per
checkpoint, how many tensors are bit-identical and the largest absolute and relative difference, and exits 1
when any tensor differs by more than ``--atol`` (default 0: bit-identical, what the same machine, torch build
and thread count give). The file bytes are not compared: a checkpoint also records the recipe it came from
(for example which stages ran in that invocation), which does not change the weights.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

import torch

CHECKPOINTS = ("magicpoint.pt", "superpoint.pt", "superglue.pt")


@dataclass(frozen=True)
class CheckpointDiff:
    """How one checkpoint's weights in folder b differ from folder a's."""

    name: str
    tensors: int
    identical: int
    max_abs: float
    max_rel: float  # max |a - b| / max(|a|) over each tensor, the worst tensor
    worst: str  # the tensor with the largest absolute difference ("" when all are identical)
    missing: tuple[str, ...] = ()  # keys only one side has, or a file one side lacks

    def within(self, atol: float) -> bool:
        return not self.missing and self.max_abs <= atol


def _weights(path: Path) -> dict[str, torch.Tensor]:
    ck = torch.load(path, map_location="cpu", weights_only=True)
    # training_state_dict (with batch norm) is what training continues from; state_dict is what is exported.
    out = {f"state_dict.{k}": v for k, v in ck["state_dict"].items()}
    out.update({f"training_state_dict.{k}": v for k, v in ck.get("training_state_dict", {}).items()})
    return out


def compare_checkpoint(a: Path, b: Path) -> CheckpointDiff:
    if not a.exists() or not b.exists():
        absent = a if not a.exists() else b
        return CheckpointDiff(a.name, 0, 0, float("inf"), float("inf"), "", (f"no file {absent}",))
    wa, wb = _weights(a), _weights(b)
    missing: tuple[str, ...] = tuple(sorted(set(wa) ^ set(wb)))
    identical, max_abs, max_rel, worst = 0, 0.0, 0.0, ""
    for key in sorted(set(wa) & set(wb)):
        ta, tb = wa[key], wb[key]
        if ta.shape != tb.shape:
            missing += (f"{key}: shape {tuple(ta.shape)} vs {tuple(tb.shape)}",)
            continue
        if torch.equal(ta, tb):
            identical += 1
            continue
        diff = float((ta.double() - tb.double()).abs().max())
        scale = float(ta.double().abs().max()) or 1.0
        max_rel = max(max_rel, diff / scale)
        if diff > max_abs:
            max_abs, worst = diff, key
    return CheckpointDiff(a.name, len(set(wa) & set(wb)), identical, max_abs, max_rel, worst, missing)


def compare_folders(a: Path, b: Path, names: tuple[str, ...] = CHECKPOINTS) -> list[CheckpointDiff]:
    return [compare_checkpoint(a / n, b / n) for n in names]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m lab.models.training.compare", description=__doc__)
    p.add_argument("a", type=Path, help="a training folder (e.g. models/superpoint-superglue/training)")
    p.add_argument("b", type=Path, help="another one (e.g. the --out of a re-run)")
    p.add_argument("--atol", type=float, default=0.0, help="largest absolute difference accepted (default 0)")
    args = p.parse_args(argv)
    ok = True
    for d in compare_folders(args.a, args.b):
        state = "OK" if d.within(args.atol) else "DIFFERS"
        print(
            f"{d.name:14s} {state:7s} {d.identical}/{d.tensors} tensors identical, "
            f"max |diff| {d.max_abs:.3g} (relative {d.max_rel:.3g}){' in ' + d.worst if d.worst else ''}"
        )
        for m in d.missing:
            print(f"  only on one side: {m}")
        ok &= d.within(args.atol)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
