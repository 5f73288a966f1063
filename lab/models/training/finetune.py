# mypy: disable-error-code="import-not-found,import-untyped,misc,no-any-return"
"""``gangue models finetune``: LighterGlue fine-tuned on the pipeline's matcher inputs, then exported.

Render belt scenes at non-benchmark seeds and run the shipped extractors on them as the sorting-time path
does (:mod:`matcher_data`), add warped real photographs (:mod:`photo_warps`, rehearsal of what the published
network learned from photos), fine-tune the published LighterGlue stopped after ``depth`` layers
(:mod:`lighterglue`) and write ``lighterglue-belt-d<depth>.pt`` with its summary and log to the checkpoint
folder; the command then exports it (with the rest, byte-identical) into the models folder as the matcher
``lighterglue-belt-d<depth>`` (:func:`lab.models.export.xfeat.export_models`). Export environment only (torch).
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from appliance.base.files import sha256_file
from appliance.base.paths import REPO_ROOT
from appliance.models import MODELS_DIR, finetuned_name
from appliance.models.runtime import read_manifest

if TYPE_CHECKING:
    from lab.models.training.lighterglue import FinetuneSettings


def checkpoint_label(path: Path) -> str:
    """How a summary names the checkpoint a run went on from: its path in this repository where it lies in
    it (a shipped checkpoint, found again in git by that path and its sha256), else its absolute path (a bare
    file name would find nothing later)."""
    full = path.resolve()
    try:
        return full.relative_to(REPO_ROOT.resolve()).as_posix()
    except ValueError:
        return str(full)


def finetune_matcher(
    out_dir: Path,
    *,
    scenes: int,
    held_out_scenes: int,
    settings: Sequence[FinetuneSettings],
    photo_warps: int = 0,
    threads: int = 2,
    levels: Sequence[tuple[str, str]] | None = None,
    init: Path | None = None,
    scene_seed: int | None = None,
    models_dir: Path = MODELS_DIR,
    progress: Callable[[str], None] = print,
) -> list[Path]:
    """Render and extract the scenes once (and ``photo_warps`` warped real photos, mixed into the training
    samples so the network keeps what it learned from photographs), then fine-tune once per entry of
    ``settings`` (one per depth); write each checkpoint, its summary (``.json``) and log (``.jsonl``); return
    the checkpoints. ``levels``: the (dataset, level) cycle the scenes follow (default every level once; a
    level named twice gets twice the scenes). ``init``: a fine-tuned checkpoint to go on from (one depth).
    ``scene_seed``: the first scene seed (default TRAIN_SEED_BASE; going on from a checkpoint, pick seeds
    its own run did not render, so that the held-out scenes are new to it)."""
    import torch

    from lab.models.export.xfeat import LIGHTERGLUE_WEIGHTS, source_files
    from lab.models.training.data import TRAIN_SEED_BASE
    from lab.models.training.lighterglue import finetune
    from lab.models.training.matcher_data import all_levels, check_level, networks_locator, pipeline_samples

    first_seed = TRAIN_SEED_BASE if scene_seed is None else scene_seed
    cycle = all_levels() if levels is None else [check_level(d, lv) for d, lv in levels]
    if init is not None and len(settings) != 1:
        raise ValueError(f"--init goes on from one checkpoint: one depth, got {len(settings)}")
    if held_out_scenes >= scenes:
        raise ValueError(f"--held-out-scenes {held_out_scenes} must be below --scenes {scenes}")
    depths = [s.depth for s in settings]
    if len(set(depths)) != len(depths):
        raise ValueError(f"one fine-tuning per depth, got depths {depths}")
    published = source_files()
    dist, files = published.dist, published.files
    reference = torch.load(files[LIGHTERGLUE_WEIGHTS], map_location="cpu", weights_only=True)
    init_state, init_info = None, None
    if init is not None:
        if not init.is_file():
            raise ValueError(f"--init {init}: no such checkpoint")
        init_info = {"file": checkpoint_label(init), "sha256": sha256_file(init)}  # before the run may overwrite it
        init_state = torch.load(init, map_location="cpu", weights_only=True)
    progress(f"rendering {scenes} belt scenes at seeds {first_seed}+ and extracting them as the pipeline does")
    locator = networks_locator()  # one set of ONNX sessions for the scenes and the photo warps
    samples = pipeline_samples(scenes, seed=first_seed, levels=cycle, log=progress, locator=locator)
    photo_names: list[str] = []
    if photo_warps:
        from lab.models.training.photo_warps import photo_samples, training_photos

        photo_names = [n for n, _ in training_photos()]
        progress(f"warping {photo_warps} real photos ({len(photo_names)} photos, none of GD-PH's or the check's)")
        samples = samples + photo_samples(photo_warps, locator.models, log=progress)
    out_dir.mkdir(parents=True, exist_ok=True)
    manifest = read_manifest(models_dir)
    extractors = {
        n: {"file": e["file"], "sha256": sha256_file(models_dir / e["file"])}
        for n, e in manifest["models"].items()
        if e.get("role") in ("extractor", "sorting_extractor")
    }
    written: list[Path] = []
    for one in settings:
        name = finetuned_name(one.depth)
        log_path = out_dir / f"{name}.jsonl"
        with log_path.open("w") as log_file:

            def log(entry: dict[str, object]) -> None:
                log_file.write(json.dumps(entry) + "\n")
                log_file.flush()
                held = entry.get("held_out")
                extra = f", held out {held}" if held else ""
                progress(f"step {entry['step']}: loss {float(entry['loss']):.4f}{extra}")  # type: ignore[arg-type]

            progress(f"fine-tuning {name}: {one.steps} steps of {one.batch} matcher calls")
            glue, summary = finetune(
                reference,
                samples,
                one,
                held_out_scenes=held_out_scenes,
                threads=threads,
                init_state=init_state,
                log=log,
            )
        summary.update(
            {
                "name": name,
                "base_weights": {
                    "package": dist.metadata["Name"],
                    "version": dist.version,
                    "weights_file": LIGHTERGLUE_WEIGHTS,
                    "weights_sha256": sha256_file(files[LIGHTERGLUE_WEIGHTS]),
                },
                "data": {
                    "scenes": scenes,
                    "held_out_scenes": held_out_scenes,
                    "scene_seeds_from": first_seed,
                    "source": "simulator.datasets, every level of GD-OT/ST/RT/CX in turn, at non-benchmark seeds"
                    if levels is None
                    else "simulator.datasets, the levels of 'levels' in turn, at non-benchmark seeds",
                    "levels": None if levels is None else [f"{d}/{lv}" for d, lv in cycle],
                    "matcher_calls_per_scene": 2,
                    "photo_warps": photo_warps,
                    "photo_warp_photos": photo_names,
                    "photo_warp_source": "lab.models.training.photo_warps (whole images, never held out)",
                    "features_from": extractors,
                },
                "threads": threads,
                "init_checkpoint": init_info,
                "torch": torch.__version__,
            }
        )
        ckpt = out_dir / f"{name}.pt"
        state = {k: v.detach().clone().contiguous() for k, v in glue.state_dict().items()}
        torch.save(state, ckpt)
        summary["checkpoint_sha256"] = sha256_file(ckpt)
        ckpt.with_suffix(".json").write_text(json.dumps(summary, indent=2, sort_keys=True) + "\n")
        progress(f"wrote {ckpt} and its summary {ckpt.with_suffix('.json')}")
        written.append(ckpt)
    return written
