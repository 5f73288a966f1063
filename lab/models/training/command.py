"""``gangue train``: the self-supervised SuperPoint + SuperGlue recipe from the command line.

Needs the export extra (torch); imported lazily so the runtime CLI works without it.
"""

from __future__ import annotations

import argparse
import importlib.util
from pathlib import Path
from typing import Any

from appliance.base.errors import GangueError

STAGE_CHOICES = ("all", "magicpoint", "adaptation", "joint", "superglue")
_ORDER = ("magicpoint", "adaptation", "joint", "superglue")


def add_train_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``train`` subcommand to an argparse ``subparsers`` object; sets ``func``."""
    p = subparsers.add_parser(
        "train",
        help="self-supervised SuperPoint + SuperGlue training (synthetic shapes, homographic adaptation, pairs)",
        description="Self-supervised SuperPoint (MagicPoint -> homographic adaptation -> joint) and SuperGlue "
        "training on a CPU, deterministic from --seed; then the ONNX export. Needs the export extra (torch).",
    )
    p.add_argument("--out", type=Path, default=Path("models/superpoint-superglue/training"), help="checkpoint folder")
    p.add_argument("--preset", default="small", choices=("small", "full"), help="network size (default small)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--images", type=Path, action="append", default=[], metavar="DIR",
                   help="a folder of the plant's own belt images (recursive; repeatable)")  # fmt: skip
    p.add_argument("--belt-scenes", type=int, default=60, metavar="N",
                   help="simulated belt scenes to render at non-benchmark seeds (default 60; 0: none)")  # fmt: skip
    p.add_argument("--no-photos", action="store_true", help="do not use scikit-image's bundled photos")
    p.add_argument("--init", type=Path, default=None, metavar="DIR",
                   help="fine-tune from the superpoint.pt (and superglue.pt) in DIR; skips magicpoint")  # fmt: skip
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--stage", choices=STAGE_CHOICES, default="all", help="run the stages up to this one (default all)")
    p.add_argument("--only", action="store_true",
                   help="with --stage: run that stage alone, reading earlier results from --out or --init")  # fmt: skip
    p.add_argument("--magicpoint-steps", type=int, default=None)
    p.add_argument("--magicpoint-batch", type=int, default=None)
    p.add_argument("--adaptation-images", type=int, default=None)
    p.add_argument("--adaptation-homographies", type=int, default=None)
    p.add_argument("--joint-steps", type=int, default=None)
    p.add_argument("--joint-batch", type=int, default=None)
    p.add_argument("--superglue-steps", type=int, default=None)
    p.add_argument("--superglue-batch", type=int, default=None)
    p.add_argument("--superglue-top-k", type=int, default=None)
    p.add_argument("--eval-pairs", type=int, default=None)
    p.add_argument("--export-to", type=Path, default=Path("models/superpoint-superglue"), metavar="DIR")
    p.add_argument("--no-export", action="store_true", help="do not export ONNX after training")
    p.set_defaults(func=run_train)
    return p


def _stages(stage: str, only: bool) -> tuple[str, ...]:
    if stage == "all":
        return _ORDER
    if only:
        return (stage,)
    return _ORDER[: _ORDER.index(stage) + 1]


def run_train(args: argparse.Namespace) -> int:
    if importlib.util.find_spec("torch") is None:
        raise GangueError(
            "gangue train needs torch: install the export extra in a separate virtualenv "
            "(pip install torch==2.13.0 && pip install -e '.[export]')"
        )
    from lab.models.training.recipe import train

    overrides: dict[str, Any] = {}
    for name in (
        "magicpoint_steps", "magicpoint_batch", "adaptation_images", "adaptation_homographies", "joint_steps",
        "joint_batch", "superglue_steps", "superglue_batch", "superglue_top_k", "eval_pairs",
    ):  # fmt: skip
        value = getattr(args, name, None)
        if value is not None:
            overrides[name] = value
    stages = _stages(args.stage, args.only)
    summary = train(
        args.out,
        preset=args.preset,
        seed=args.seed,
        stages=stages,
        images_dirs=args.images,
        belt_scenes=args.belt_scenes,
        photos=not args.no_photos,
        init=args.init,
        threads=args.threads,
        log=print,
        **overrides,
    )
    ev = summary.get("evaluation")
    if ev:
        print("evaluation: " + ", ".join(f"{k} {v:.3f}" for k, v in ev.items()))
    print(f"checkpoints in {args.out}; {summary['seconds'].get('total', 0.0):.0f} s")

    sp, sg = Path(args.out) / "superpoint.pt", Path(args.out) / "superglue.pt"
    if args.no_export or "superglue" not in stages:
        return 0
    if not (sp.exists() and sg.exists()):
        print("no export: superpoint.pt or superglue.pt missing")
        return 0
    from lab.models.export import export_spsg

    export_spsg(sp, sg, Path(args.export_to), progress=print)
    print(f"exported ONNX to {args.export_to}")
    return 0
