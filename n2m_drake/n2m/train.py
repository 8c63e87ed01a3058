"""N2M training CLI: an N2MNet on the augmented samples of a rollout directory.

    python -m n2m_drake.n2m.train --task pick --data outputs/n2m_rollouts/pick \\
        --output_dir outputs/n2m_train [--epochs N | --steps S] [--max_minutes M] \\
        [--encoder point_bert] \\
        [--pretrained outputs/n2m_pretrain/<run>/encoder.pt] \\
        [--teacher A.pt B.pt ...]                 # distil an ensemble (n2m.distill)
        [--copy_to artifacts/checkpoints/pick.pt]
    python -m n2m_drake.n2m.train --resume outputs/n2m_train/<date>/<time>_pick_point_bert_s0
    python -m n2m_drake.n2m.train --task pick --data <dir> --debug      # seconds

The successful rollouts of ``--data`` are split *by rollout* into train / validation
(`N2MDataset`, ``--val_fraction``); every kept viewpoint of a rollout is one item, rendered and
augmented on the fly in a DataLoader worker, which also computes the FPS + kNN grouping, while
the main process trains (`fitting.fit`: AdamW, warm-up + cosine over the whole run, bf16 autocast
where the CPU runs bf16 natively, else fp32 — `n2m_drake.cpu` — with the loss in fp32). After
every epoch the validation NLL (fixed samples: epoch 0's
transforms) and the mode-mean errors are measured and the run directory is updated atomically:

``config.json``      everything resolved (model, loss, optimizer, augmentation, data split)
                     and ``machine``: the CPU, torch's capability and the precision chosen
``metrics.json``     per-epoch train loss terms, validation NLL / errors, times
``checkpoint_last.pt`` model + optimizer + schedule state (``--resume`` continues from it,
                     giving the same weights as an uninterrupted run)
``checkpoint_best.pt`` the epoch with the lowest validation NLL (what `N2MPredictor` loads)

Budget: ``--max_minutes`` (default 15, design §9). After the first epoch the run measures its
epoch time and, if the planned epochs would not fit, shortens the plan (and the cosine schedule)
once so the run still anneals within the budget; the budget is also a hard stop, and
``--resume RUN --max_minutes M`` continues a run it stopped with a new total of M minutes.
The K of the mixture defaults to the task's number of reference poses (2 for close_drawer).
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import json
import math
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from n2m_drake.cli import (
    UserError,
    check_output_dir,
    check_output_file,
    run_main,
)
from n2m_drake.cpu import cpu_info
from n2m_drake.n2m.batches import collate, owned, to_batch, validate, validation_items
from n2m_drake.n2m.data.dataset import N2MDataset
from n2m_drake.n2m.data.loader import EpochSampler, make_dataloader, one_thread_beside_workers
from n2m_drake.n2m.data.rollouts import read_manifest
from n2m_drake.n2m.distill import Teacher, load_teacher
from n2m_drake.n2m.fitting import fit, make_optimizer
from n2m_drake.n2m.model import (
    N2MNet,
    build_model,
    load_checkpoint,
    save_checkpoint,
)
from n2m_drake.n2m.pretrain import load_pretrained
from n2m_drake.n2m.train_config import (
    MACHINE_KEY,
    RunConfig,
    budget_minutes,
    config_from_args,
    parse_args,
)
from n2m_drake.runs import flatten_dict, make_run_dir, write_json

CONFIG = "config.json"
METRICS = "metrics.json"
COMMANDS = "commands.json"  # the invocations that made and resumed the run, in order
CHECKPOINT_LAST = "checkpoint_last.pt"
CHECKPOINT_BEST = "checkpoint_best.pt"


def _datasets(config: RunConfig, cache_dir: Path) -> tuple[N2MDataset, N2MDataset]:
    common = dict(
        val_fraction=config.val_fraction,
        split_seed=config.split_seed,
        config=config.augment,
        lenient=True,
        cache_dir=cache_dir,
        max_rollouts=config.max_rollouts,
        max_scenes=config.max_scenes,
        capture_workers=max(1, os.cpu_count() or 1),  # simulator views only; before training
    )
    train = N2MDataset(config.data, split="train", **common)
    val = N2MDataset(config.data, split="val", **common)
    if len(train) == 0:
        raise ValueError(
            f"{config.data}: no training items (successful rollouts in the train split: "
            f"{len(train.rollouts)}); collect more successes"
        )
    return train, val


def _check_task(config: RunConfig) -> None:
    manifest = json.loads((Path(config.data) / "manifest.json").read_text())
    if manifest.get("task") != config.task:
        raise ValueError(
            f"{config.data} holds rollouts of task {manifest.get('task')!r}, not {config.task!r}"
        )


def _teacher(config: RunConfig, student: N2MNet) -> Teacher | None:
    """The ensemble `config.teachers` names, checked against the student (None: no
    distillation); a teacher that does not fit is the user's error."""
    if not config.teachers:
        return None
    try:
        return load_teacher(
            config.teachers, config.task, dataclasses.asdict(config.augment), student
        )
    except ValueError as e:
        raise UserError(str(e)) from e


def load_pretrained_encoder(model: N2MNet, path: str) -> None:
    """Copy encoder weights saved by `n2m.pretrain` into `model` (configs must match, except
    the number of FPS centres, which no weight depends on: a token's weights are shared)."""
    state, encoder_cfg = load_pretrained(path)
    if hasattr(encoder_cfg, "num_groups") and hasattr(model.encoder.config, "num_groups"):
        encoder_cfg = dataclasses.replace(encoder_cfg, num_groups=model.encoder.config.num_groups)
    if encoder_cfg != model.encoder.config:
        raise ValueError(
            f"{path}: pretrained encoder config {encoder_cfg} differs from the model's "
            f"{model.encoder.config}"
        )
    model.encoder.load_state_dict(state, strict=True)


def train(
    config: RunConfig,
    run_dir: Path,
    *,
    progress: bool = True,
    resume: bool = False,
    stop_after_epochs: int | None = None,
    cache_dir: Path | None = None,
):
    """Train (or resume) the run in `run_dir`; returns the final metrics dict.

    `stop_after_epochs` ends this call after that many epochs (the run stays resumable),
    as a kill between epochs would. `cache_dir` holds the rollouts' viewpoint selections and
    view indices (`data.view_cache`; default ``<output_dir>/viewpoint_cache``, beside the
    run directories): exact, so it changes no result, only the loader's cost."""
    cache_dir = run_dir.parent.parent / "viewpoint_cache" if cache_dir is None else cache_dir
    with one_thread_beside_workers(config.num_workers):
        return _train(config, run_dir, progress, resume, stop_after_epochs, Path(cache_dir))


def _train(config, run_dir, progress, resume, stop_after_epochs, cache_dir) -> dict[str, Any]:
    from tqdm import tqdm

    _check_task(config)
    torch.manual_seed(config.seed)
    train_ds, val_ds = _datasets(config, cache_dir)
    model = build_model(config.model, seed=config.seed)
    teacher = _teacher(config, model)
    levels = model.grouping_levels()
    collate_fn = functools.partial(collate, levels=levels)
    items_per_epoch = len(train_ds)
    if config.max_items_per_epoch is not None:
        items_per_epoch = min(items_per_epoch, config.max_items_per_epoch)
    # One sampler for the whole run (the epoch travels with its indices); with views in
    # groups it may hold fewer items (each rollout's remainder is left out in turn).
    sampler = EpochSampler(
        len(train_ds),
        items_per_epoch,
        seed=config.seed,
        groups=train_ds.item_rollouts if config.views_per_rollout > 1 else None,
        group_size=config.views_per_rollout,
    )
    if len(sampler) == 0:
        raise ValueError(
            f"{config.data}: no rollout has {config.views_per_rollout} training views "
            "(--views_per_rollout)"
        )
    items_per_epoch = len(sampler)
    steps_per_epoch = max(1, items_per_epoch // config.batch_size)
    planned_epochs = config.epochs
    if config.steps is not None:
        planned_epochs = -(-config.steps // steps_per_epoch)  # whole epochs reaching them
    requested_epochs = planned_epochs  # before the time budget shortens the plan, if it does
    history: list[dict[str, Any]] = []
    best_nll = math.inf
    step = 0
    start_epoch = 0
    train_seconds = 0.0
    optimizer = make_optimizer(model, config.optim)
    if resume:
        loaded = load_checkpoint(run_dir / CHECKPOINT_LAST, expected_config=config.model)
        model.load_state_dict(loaded.model.state_dict())
        state = loaded.extra
        fused = [group.get("fused") for group in optimizer.param_groups]
        optimizer.load_state_dict(state["optimizer"])
        for group, value in zip(optimizer.param_groups, fused, strict=True):
            group["fused"] = value  # a run stored with the per-tensor loop resumes fused
        step, start_epoch = int(state["step"]), int(state["epoch"]) + 1
        planned_epochs = int(state["planned_epochs"])
        history = list(json.loads((run_dir / METRICS).read_text())["history"])[:start_epoch]
        best_nll = min([h["val_nll"] for h in history if math.isfinite(h["val_nll"])] + [math.inf])
        train_seconds = float(state["train_seconds"])
    else:
        if config.pretrained:
            load_pretrained_encoder(model, config.pretrained)
        if config.init_from_labels and len(train_ds.rollouts) >= config.model.head.num_components:
            model.head.initialize_from_poses(_sample_labels(train_ds, seed=config.seed))
    # The validation samples are fixed (epoch 0's draws; the subset depends on the split
    # only): render and group them once, counted in the time budget.
    t_val = time.perf_counter()
    val_ds.set_epoch(0)
    loader = make_dataloader(
        validation_items(val_ds, config.max_val_items, config.split_seed),  # type: ignore[arg-type]
        batch_size=config.batch_size,
        shuffle=False,
        num_workers=config.num_workers,
        collate_fn=collate_fn,
    )
    # Cloned: a worker's tensors live in shared memory, a few file handles per batch.
    val_batches = [owned(c) for c in loader]
    train_seconds += time.perf_counter() - t_val
    budget_s = config.max_minutes * 60.0 if config.max_minutes else None
    print(
        f"n2m.train: {len(train_ds.rollouts)} train / {len(val_ds.rollouts)} val rollouts, "
        f"{len(train_ds)} / {len(val_ds)} items, {steps_per_epoch} steps per epoch, "
        f"{planned_epochs} epochs planned -> {run_dir}",
        flush=True,
    )
    # One loader for the whole run: persistent workers, the epoch carried by the sampler.
    loader = make_dataloader(
        train_ds,
        batch_size=config.batch_size,
        num_workers=config.num_workers,
        drop_last=items_per_epoch >= config.batch_size,
        collate_fn=collate_fn,
        sampler=sampler,
    )
    epoch = start_epoch
    while epoch < planned_epochs:
        t0 = time.perf_counter()
        sampler.set_epoch(epoch)
        batches = (to_batch(c) for c in itertools.islice(loader, steps_per_epoch))
        if progress:
            batches = tqdm(batches, total=steps_per_epoch, desc=f"epoch {epoch}", leave=False)
        optim = dataclasses.replace(config.optim, max_steps=planned_epochs * steps_per_epoch)
        result = fit(
            model, batches, config.loss, optim, optimizer, start_step=step, teacher=teacher
        )
        step += result.steps
        val = validate(model, val_batches, config.optim.bf16_autocast)
        epoch_s = time.perf_counter() - t0
        train_seconds += epoch_s
        means = {k: float(np.mean([h[k] for h in result.history])) for k in result.history[0]}
        record = {
            "epoch": epoch,
            "step": step,
            "train_loss": means["loss"],
            "train_nll": means["nll"],
            "train_view_consistency": means.get("view_consistency"),
            "train_distillation": means.get("distillation"),
            "teacher_s": means.get("teacher_s"),
            "lr": result.history[-1]["lr"],
            "skipped_steps": result.skipped_steps,
            "epoch_s": epoch_s,
            **val,
        }
        history.append(record)
        if epoch == start_epoch == 0 and budget_s is not None:
            affordable = max(1, int(budget_s // max(epoch_s, 1e-6)))
            if affordable < planned_epochs:
                print(f"n2m.train: budget fits {affordable} of {planned_epochs} epochs", flush=True)
                planned_epochs = affordable
        extra = {
            "task": config.task,
            "epoch": epoch,
            "step": step,
            "planned_epochs": planned_epochs,
            "train_seconds": train_seconds,
            "optimizer": optimizer.state_dict(),
            "augment": dataclasses.asdict(config.augment),
            "val_nll": val["val_nll"],
        }
        improved = math.isfinite(val["val_nll"]) and val["val_nll"] < best_nll
        no_val = not math.isfinite(val["val_nll"])
        if improved or no_val:
            best_nll = val["val_nll"] if improved else best_nll
            best_extra = {k: v for k, v in extra.items() if k != "optimizer"}
            save_checkpoint(run_dir / CHECKPOINT_BEST, model, config.model, best_extra)
        save_checkpoint(run_dir / CHECKPOINT_LAST, model, config.model, extra)
        metrics = _metrics(
            history, planned_epochs, requested_epochs, train_seconds, best_nll, train_ds, val_ds
        )
        write_json(run_dir / METRICS, metrics)
        print(
            f"epoch {epoch}: loss {record['train_loss']:.3f} val_nll {val['val_nll']:.3f} "
            f"pos {val['val_pos_err_m']:.3f} m yaw {val['val_yaw_err_deg']:.1f} deg "
            f"({epoch_s:.0f} s)",
            flush=True,
        )
        epoch += 1
        if stop_after_epochs is not None and epoch - start_epoch >= stop_after_epochs:
            break
        if budget_s is not None and train_seconds >= budget_s and epoch < planned_epochs:
            print("n2m.train: time budget spent, stopping", flush=True)
            break
    return _metrics(
        history, planned_epochs, requested_epochs, train_seconds, best_nll, train_ds, val_ds
    )


def _metrics(
    history, planned_epochs, requested_epochs, train_seconds, best_nll, train_ds, val_ds
) -> dict:
    return {
        "history": history,
        "epochs_done": len(history),
        "planned_epochs": planned_epochs,
        # The epochs --epochs / --steps asked for: more than epochs_done when the time budget
        # cut the run (its plan shortened after the first epoch, or its hard stop), which
        # makes the result depend on the machine's load; `experiments.study` reports it.
        "requested_epochs": requested_epochs,
        "train_seconds": train_seconds,
        "best_val_nll": best_nll if math.isfinite(best_nll) else None,
        "train_rollouts": train_ds.rollout_indices,
        "val_rollouts": val_ds.rollout_indices,
        "skipped_rollout_files": train_ds.errors + val_ds.errors,
    }


def _sample_labels(dataset: N2MDataset, seed: int, num: int = 256) -> np.ndarray:
    """Labels (in the sample frame) of up to `num` items, for the head's k-means start."""
    rng = np.random.default_rng(seed)
    picks = rng.choice(len(dataset), min(num, len(dataset)), replace=False)
    return np.stack([dataset[int(i)]["label"].numpy() for i in picks]).astype(np.float64)


def main(argv: list[str] | None = None) -> Path:
    args = parse_args(argv)
    if args.copy_to is not None:
        check_output_file(args.copy_to, "--copy_to")
    if args.resume is not None:
        run_dir = args.resume
        if not (run_dir / CONFIG).is_file() or not (run_dir / CHECKPOINT_LAST).is_file():
            raise UserError(f"--resume: {run_dir} has no {CONFIG} / {CHECKPOINT_LAST}")
        stored = json.loads((run_dir / CONFIG).read_text())
        stored.pop(MACHINE_KEY, None)
        config = RunConfig.from_dict(stored)
        # Fields added since the run was stored take their defaults (what the run used).
        stored = flatten_dict(stored)
        loaded = flatten_dict(json.loads(json.dumps(config.to_dict())))
        if any(k not in loaded or loaded[k] != v for k, v in stored.items()):
            raise UserError(f"--resume: {run_dir / CONFIG} does not round-trip")
        if args.max_minutes is not None:  # a new total budget: a run its budget cut continues
            config = dataclasses.replace(config, max_minutes=budget_minutes(args.max_minutes))
            machine = json.loads((run_dir / CONFIG).read_text()).get(MACHINE_KEY)
            write_json(run_dir / CONFIG, config.to_dict() | {MACHINE_KEY: machine})
        resume = True
    else:
        check_output_dir(args.output_dir)
        read_manifest(args.data)  # a missing or corrupt rollout directory, before any work
        if args.pretrained:
            load_pretrained(args.pretrained)
        config = config_from_args(args)
        _teacher(config, build_model(config.model))  # a teacher that does not fit, before work
        label = config.model.encoder.name + ("_debug" if args.debug else "")
        run_dir = make_run_dir(args.output_dir, config.task, label, config.seed)
        write_json(run_dir / CONFIG, config.to_dict() | {MACHINE_KEY: cpu_info()})
        resume = False
    # Every invocation that worked on the run, in order: the first made it, the others resumed
    # it (what the copied checkpoint's metrics name as its command).
    command = "python -m n2m_drake.n2m.train " + " ".join(sys.argv[1:] if argv is None else argv)
    commands_file = run_dir / COMMANDS
    if commands_file.is_file():
        commands = json.loads(commands_file.read_text())
    else:  # a run made before runs recorded their commands
        commands = ["(the command that made this run was not recorded)"] if resume else []
    commands = [*commands, command]
    write_json(commands_file, commands)
    metrics = train(
        config, run_dir, progress=not args.no_progress, resume=resume, cache_dir=args.cache_dir
    )
    if args.copy_to is not None:
        args.copy_to.parent.mkdir(parents=True, exist_ok=True)
        tmp = args.copy_to.with_name(f".{args.copy_to.name}.tmp")
        shutil.copyfile(run_dir / CHECKPOINT_BEST, tmp)
        tmp.replace(args.copy_to)
        write_json(
            args.copy_to.with_suffix(".metrics.json"),
            metrics | {"command": commands[0], "commands": commands},
        )
        write_json(
            args.copy_to.with_suffix(".config.json"), config.to_dict() | {MACHINE_KEY: cpu_info()}
        )
    print(f"n2m.train: best val NLL {metrics['best_val_nll']} -> {run_dir}", flush=True)
    return run_dir


if __name__ == "__main__":
    raise SystemExit(run_main(main))
