# mypy: disable-error-code="import-not-found,import-untyped,misc,no-any-return"
"""The whole self-supervised SuperPoint + SuperGlue recipe, stage by stage, deterministic from a seed.

Stages, in order (``stages`` picks a subset; a stage's missing inputs are loaded from ``out_dir`` or
``init``):

1. ``magicpoint``: detector on synthetic shapes -> ``magicpoint.pt`` (skipped when ``init`` is given);
2. ``adaptation``: homographic adaptation of the detector on the training images -> pseudo labels (in memory);
3. ``joint``: SuperPoint detector + descriptor on homography pairs of the labelled images -> ``superpoint.pt``
   (``joint`` always runs ``adaptation`` first);
4. ``superglue``: SuperGlue on homography pairs with the frozen SuperPoint -> ``superglue.pt``;

then an evaluation on held-out pairs. ``train-log.jsonl`` gets one JSON object per logged step.
Checkpoints are ``torch.save`` of {"model", "config", "state_dict", "recipe"}.

Defaults (preset "small") are sized for a 2-core CPU, about 50 minutes in all (see ``DEFAULT_STEPS``).
Determinism: the same seed and thread count give bit-identical weights (torch deterministic algorithms,
one numpy Generator per stage derived from the seed, no worker processes).
"""

from __future__ import annotations

import json
import platform
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from appliance.base.machine import machine_info
from lab.models.definitions.superglue import SuperGlue, SuperGlueConfig, superglue_config
from lab.models.definitions.superpoint import SuperPoint, SuperPointConfig, SuperPointExtractor, superpoint_config
from lab.models.training import data as tdata
from lab.models.training import superglue as tsg
from lab.models.training import superpoint as tsp
from lab.models.training.homography import ADAPTATION, PAIRS, PhotometricConfig

STAGES = ("magicpoint", "adaptation", "joint", "superglue")

# Measured on the idle 2-core appliance CPU (preset "small", torch 2.13, 2 threads; the run's log is
# models/superpoint-superglue/training/train-log.jsonl): scene rendering 200 s, magicpoint (batch 16, 128x160)
# 0.55 s per step, adaptation 1.96 s per image (32 views, 240x320), joint (2 pairs, 240x320) 0.74 s per step,
# superglue (1 pair, 256 keypoints, extraction included) 0.30 s per step. These defaults: 3 + 23 + 5 + 18 + 10
# min, about an hour. MagicPoint needs its 2500 steps: at 600 it had not left the all-dustbin plateau.
DEFAULT_STEPS: dict[str, int] = {
    "magicpoint_steps": 2500,
    "adaptation_images": 150,
    "joint_steps": 1500,
    "superglue_steps": 2000,
}


def _stage_rng(seed: int, stage: str) -> np.random.Generator:
    return np.random.default_rng([seed, STAGES.index(stage) if stage in STAGES else 99])


def sp_config_from_dict(d: dict[str, Any]) -> SuperPointConfig:
    d = dict(d)
    d["widths"] = tuple(d["widths"])
    return SuperPointConfig(**d)


def sg_config_from_dict(d: dict[str, Any]) -> SuperGlueConfig:
    d = dict(d)
    d["keypoint_encoder"] = tuple(d["keypoint_encoder"])
    return SuperGlueConfig(**d)


def save_checkpoint(path: Path, model: str, config: Any, net: torch.nn.Module, recipe: dict[str, Any]) -> None:
    """``state_dict`` in the release layout (batch norm folded: what is exported); a SuperPoint trained with
    batch norm also keeps ``training_state_dict`` (with it) so that training can go on from the file."""
    extra: dict[str, Any] = {}
    if isinstance(net, SuperPoint) and net.bn is not None:
        extra["training_state_dict"] = {k: v.detach().clone() for k, v in net.state_dict().items()}
        was_training = net.training
        folded = net.eval().folded()
        net.train(was_training)
        net = folded
    state = {k: v.detach().clone() for k, v in net.state_dict().items()}
    recipe = json.loads(json.dumps(recipe, default=str))  # plain types only: loads with weights_only=True
    torch.save({"model": model, "config": config.to_dict(), "state_dict": state, "recipe": recipe, **extra}, path)


def load_superpoint(path: Path) -> SuperPoint:
    ck = torch.load(path, map_location="cpu", weights_only=True)
    if ck.get("model") != "superpoint":
        raise ValueError(f"{path} is not a SuperPoint checkpoint (model={ck.get('model')!r})")
    if "training_state_dict" in ck:  # trained here with batch norm: go on in that form
        net = SuperPoint(sp_config_from_dict(ck["config"]), batch_norm=True)
        net.load_state_dict(ck["training_state_dict"])
        return net
    net = SuperPoint(sp_config_from_dict(ck["config"]))
    net.load_state_dict(ck["state_dict"])
    return net


def load_superglue(path: Path) -> SuperGlue:
    ck = torch.load(path, map_location="cpu", weights_only=True)
    if ck.get("model") != "superglue":
        raise ValueError(f"{path} is not a SuperGlue checkpoint (model={ck.get('model')!r})")
    net = SuperGlue(sg_config_from_dict(ck["config"]))
    net.load_state_dict(ck["state_dict"])
    return net


def train(
    out_dir: Path | str,
    *,
    preset: str = "small",
    seed: int = 0,
    stages: Sequence[str] = STAGES,
    images_dirs: Sequence[Path | str] = (),
    belt_scenes: int = 60,
    photos: bool = True,
    init: Path | str | None = None,
    threads: int = 2,
    magicpoint_steps: int = DEFAULT_STEPS["magicpoint_steps"],
    magicpoint_batch: int = 16,
    magicpoint_lr: float = 1e-3,
    shapes_size: tuple[int, int] = (128, 160),
    adaptation_images: int = DEFAULT_STEPS["adaptation_images"],
    adaptation_homographies: int = 32,
    adaptation_threshold: float = 0.005,
    adaptation_top_k: int = 300,
    crop_size: tuple[int, int] = (240, 320),
    joint_steps: int = DEFAULT_STEPS["joint_steps"],
    joint_batch: int = 2,
    joint_lr: float = 1e-3,
    descriptor_lambda: float = 1.0,
    superglue_steps: int = DEFAULT_STEPS["superglue_steps"],
    superglue_batch: int = 1,
    superglue_lr: float = 3e-4,
    superglue_top_k: int = 256,
    eval_pairs: int = 20,
    log: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Run ``stages`` into ``out_dir``; returns the summary (also written to ``summary.json``)."""
    t_start = time.monotonic()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    unknown = [s for s in stages if s not in STAGES]
    if unknown:
        raise ValueError(f"unknown stage(s) {unknown}; valid: {', '.join(STAGES)}")
    run = [s for s in STAGES if s in stages]
    if "joint" in run and "adaptation" not in run:
        run.insert(run.index("joint"), "adaptation")
    init_dir = Path(init) if init is not None else None
    if init_dir is not None and "magicpoint" in run:
        run.remove("magicpoint")  # fine-tuning: the detector is already trained

    torch.manual_seed(seed)
    torch.set_num_threads(threads)
    torch.use_deterministic_algorithms(True)
    say = log or (lambda _m: None)
    log_path = out / "train-log.jsonl"
    log_file = log_path.open("a", encoding="utf-8")

    def record(entry: dict[str, object]) -> None:
        log_file.write(json.dumps(entry, sort_keys=True) + "\n")
        log_file.flush()
        parts = " ".join(
            f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in entry.items() if k != "stage"
        )
        say(f"[{entry.get('stage')}] {parts}")

    sp_cfg = superpoint_config(preset)
    sg_cfg = replace(superglue_config(preset), descriptor_dim=sp_cfg.descriptor_dim)
    settings: dict[str, Any] = {
        "preset": preset, "seed": seed, "threads": threads, "stages": run,
        "init": str(init_dir) if init_dir else None,
        "magicpoint_steps": magicpoint_steps, "magicpoint_batch": magicpoint_batch, "magicpoint_lr": magicpoint_lr,
        "shapes_size": list(shapes_size), "adaptation_images": adaptation_images,
        "adaptation_homographies": adaptation_homographies, "adaptation_threshold": adaptation_threshold,
        "adaptation_top_k": adaptation_top_k, "crop_size": list(crop_size), "joint_steps": joint_steps,
        "joint_batch": joint_batch, "joint_lr": joint_lr,
        "descriptor_loss": {**asdict(tsp.DescriptorLossConfig()), "lambda_loss": descriptor_lambda},
        "superglue_steps": superglue_steps, "superglue_batch": superglue_batch, "superglue_lr": superglue_lr,
        "superglue_top_k": superglue_top_k, "eval_pairs": eval_pairs,
        "homography_adaptation": ADAPTATION.to_dict(), "homography_pairs": PAIRS.to_dict(),
        "photometric": PhotometricConfig().to_dict(), "optimizer": "Adam",
        "torch": torch.__version__, "numpy": np.__version__, "python": platform.python_version(),
    }  # fmt: skip
    summary: dict[str, Any] = {"out_dir": str(out), "stages": run, "seconds": {}, "losses": {}}
    record({"stage": "start", "step": 0, "settings": settings, "elapsed_s": 0.0})

    # ---- data (only when a stage needs real images)
    pool = held = None
    sources: dict[str, Any] = {}
    if any(s in run for s in ("adaptation", "joint", "superglue")) or eval_pairs > 0:
        t0 = time.monotonic()
        pool = tdata.ImagePool()
        if images_dirs:
            pool.extend(tdata.load_folders(images_dirs))
            sources["folders"] = [str(d) for d in images_dirs]
        if belt_scenes > 0:
            say(f"rendering {belt_scenes} benchmark-style scenes at seeds {tdata.TRAIN_SEED_BASE}+")
            pool.extend(tdata.render_belt_scenes(belt_scenes, log=say))
            sources["belt_scenes"] = {
                "count": belt_scenes,
                "seeds": [tdata.TRAIN_SEED_BASE, tdata.TRAIN_SEED_BASE + belt_scenes - 1],
            }
        if photos:
            pool.extend(tdata.load_photos())
            sources["photos"] = "skimage.data"
        if len(pool) == 0:
            raise ValueError("no training images: give image folders, belt scenes or photos")
        pool, held = pool.split(_stage_rng(seed, "eval"), held_out=max(1, len(pool) // 10))
        sources["images"] = len(pool)
        sources["held_out"] = held.names
        summary["seconds"]["data"] = time.monotonic() - t0
        say(f"{len(pool)} training images, {len(held)} held out for the evaluation")
    settings["data_sources"] = sources

    def recipe(stage: str) -> dict[str, Any]:
        return {**settings, "stage": stage}

    # ---- SuperPoint
    net: SuperPoint | None = None
    if init_dir is not None:
        net = load_superpoint(init_dir / "superpoint.pt")
        sp_cfg = net.config
    if "magicpoint" in run:
        net = SuperPoint(sp_cfg, batch_norm=True)  # the paper trains with batch norm (folded when saved)
        res = tsp.train_magicpoint(
            net, _stage_rng(seed, "magicpoint"), steps=magicpoint_steps, batch=magicpoint_batch,
            shape=shapes_size, lr=magicpoint_lr, log=record,
        )  # fmt: skip
        save_checkpoint(out / "magicpoint.pt", "superpoint", sp_cfg, net, recipe("magicpoint"))
        summary["seconds"]["magicpoint"] = res.pop("seconds")
        summary["losses"]["magicpoint"] = res
    labelled = None
    if "adaptation" in run:
        if net is None:
            net = load_superpoint(out / "magicpoint.pt")
        assert pool is not None
        t0 = time.monotonic()
        labelled = tsp.homographic_adaptation(
            net, pool, _stage_rng(seed, "adaptation"), images=adaptation_images, shape=crop_size,
            num_homographies=adaptation_homographies, threshold=adaptation_threshold, top_k=adaptation_top_k,
            log=record,
        )  # fmt: skip
        summary["seconds"]["adaptation"] = time.monotonic() - t0
        summary["losses"]["adaptation"] = {"keypoints_mean": float(np.mean([len(k) for _, k in labelled]))}
    if "joint" in run:
        assert net is not None and labelled is not None
        res = tsp.train_joint(
            net, labelled, _stage_rng(seed, "joint"), steps=joint_steps, batch=joint_batch, lr=joint_lr,
            cfg=tsp.DescriptorLossConfig(lambda_loss=descriptor_lambda), log=record,
        )  # fmt: skip
        save_checkpoint(out / "superpoint.pt", "superpoint", sp_cfg, net, recipe("joint"))
        summary["seconds"]["joint"] = res.pop("seconds")
        summary["losses"]["joint"] = res

    # ---- SuperGlue
    sg: SuperGlue | None = None
    need_sp = "superglue" in run or eval_pairs > 0
    if need_sp and "joint" not in run:
        src = (
            out / "superpoint.pt"
            if (out / "superpoint.pt").exists() or init_dir is None
            else init_dir / "superpoint.pt"
        )
        net = load_superpoint(src) if src.exists() else net
    extractor = None
    if net is not None:
        net.eval()
        extractor = SuperPointExtractor(net=net)
        extractor.config = replace(net.config, top_k=superglue_top_k)
    if "superglue" in run:
        if extractor is None:
            raise FileNotFoundError(f"SuperGlue training needs a trained SuperPoint: none in {out} or --init")
        assert pool is not None
        torch.manual_seed(seed + 1)
        if init_dir is not None and (init_dir / "superglue.pt").exists():
            sg = load_superglue(init_dir / "superglue.pt")
            sg_cfg = sg.config
        else:
            sg = SuperGlue(sg_cfg)
        res = tsg.train_superglue(
            sg, extractor, pool, _stage_rng(seed, "superglue"), steps=superglue_steps, batch=superglue_batch,
            shape=crop_size, lr=superglue_lr, log=record,
        )  # fmt: skip
        save_checkpoint(out / "superglue.pt", "superglue", sg_cfg, sg, recipe("superglue"))
        summary["seconds"]["superglue"] = res.pop("seconds")
        summary["losses"]["superglue"] = res
    elif (out / "superglue.pt").exists() and extractor is not None:
        sg = load_superglue(out / "superglue.pt")

    # ---- evaluation on held-out images
    if eval_pairs > 0 and extractor is not None and held is not None:
        t0 = time.monotonic()
        ev = tsg.evaluate(extractor, sg, held, _stage_rng(seed, "eval"), pairs=eval_pairs, shape=crop_size)
        summary["evaluation"] = ev
        summary["seconds"]["evaluation"] = time.monotonic() - t0
        record({"stage": "evaluation", "step": 0, **ev, "elapsed_s": time.monotonic() - t0})
    summary["seconds"]["total"] = time.monotonic() - t_start
    summary["files"] = sorted(p.name for p in out.iterdir() if p.suffix in (".pt", ".jsonl"))
    # Bit-identical reruns need the same CPU model and torch build (kernels differ between CPUs).
    summary["machine"] = {**machine_info(), "torch": torch.__version__, "threads": threads}
    (out / "summary.json").write_text(json.dumps(summary, indent=2, sort_keys=True) + "\n", encoding="utf-8")
    record({"stage": "done", "step": 0, "seconds": summary["seconds"], "elapsed_s": summary["seconds"]["total"]})
    log_file.close()
    return summary
