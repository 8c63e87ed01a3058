"""A plain supervised step loop for N2MNet: AdamW, warmup + cosine schedule, bf16
autocast for the network, the loss in fp32, gradient-norm clipping.

The training CLI (run directories, checkpoints per epoch, validation) builds on `fit`;
this module only knows batches and steps. Budget training by samples seen (design §10):
`max_steps` and/or `max_time_s` bound a run.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterable
from dataclasses import dataclass, field

import torch
from torch import Tensor

from n2m_drake.cpu import native_bf16
from n2m_drake.n2m.distill import Teacher
from n2m_drake.n2m.grouping import CloudGroups
from n2m_drake.n2m.losses import LossConfig, n2m_loss
from n2m_drake.n2m.model import N2MNet


@dataclass
class Batch:
    """points (B, N, 6) xyz+rgb, groups (torch indices for the model's levels), poses (B, 3),
    and the samples' rollout ids (B,) where known (the view-consistency term pairs by them)."""

    points: Tensor
    groups: CloudGroups
    poses: Tensor
    rollouts: Tensor | None = None


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings.

    Attributes:
        lr, weight_decay: AdamW (decay applies to weight matrices only).
        warmup_steps: linear warmup over the first steps.
        max_steps: number of optimizer steps (the schedule's length).
        max_time_s: wall-time cap (None: none); if the measured step rate says the run
            would overrun it, the schedule is shortened to fit (see `fit`).
        min_lr_ratio: the cosine decays the lr to this fraction of `lr`.
        grad_clip_norm: clip the global gradient norm (None: no clipping).
        bf16_autocast: run the network under bf16 autocast (the loss stays fp32); by default
            only where the CPU runs bf16 natively (`n2m_drake.cpu.native_bf16`).
        fixed_covariance_fraction: for this first fraction of the run the head's
            covariances are held at their initial value (`GMMHeadConfig.init_std`), then
            learned. Learning Σ from the first step lets the mixture widen along the
            data instead of moving its means (the heteroscedastic-NLL pitfall): on the
            synthetic bimodal task, 300 steps reached 22 cm / 15° mode errors with Σ
            learned throughout and 4 cm / 1.9° with Σ held for the first 150 steps; with
            a k-means start (`GMMHead.initialize_from_poses`) and 70 % held, a seed that
            stalled at 15 cm with 40 % held reached 2.8 cm / 1.0°.
    """

    lr: float = 1e-3
    weight_decay: float = 0.05
    warmup_steps: int = 50
    max_steps: int = 1000
    max_time_s: float | None = None
    min_lr_ratio: float = 0.05
    grad_clip_norm: float | None = 1.0
    bf16_autocast: bool = field(default_factory=native_bf16)
    fixed_covariance_fraction: float = 0.5


_RATE_PROBE_STEPS = 10


@dataclass
class FitResult:
    """What `fit` did.

    Attributes:
        history: per step, a dict of floats: the loss terms, lr, grad_norm, step_s, progress.
        steps: optimizer steps taken by this call.
        scheduled_steps: the schedule's length (max_steps, or fewer if a time cap bound).
        seconds: wall time of this call.
        skipped_steps: steps without an update because the loss or gradients were not finite.
    """

    history: list[dict[str, float]] = field(default_factory=list)
    steps: int = 0
    scheduled_steps: int = 0
    seconds: float = 0.0
    skipped_steps: int = 0


def make_optimizer(model: torch.nn.Module, config: TrainConfig) -> torch.optim.AdamW:
    """AdamW with weight decay on ≥2-D weights only (not biases, norms, tokens); the fused
    kernel (one pass over all tensors: ~3.5x cheaper a step than the per-tensor loop on this
    ~60-tensor model, ~3 % of a training step) where every parameter is a CPU float tensor."""
    decay = [p for p in model.parameters() if p.requires_grad and p.ndim >= 2]
    no_decay = [p for p in model.parameters() if p.requires_grad and p.ndim < 2]
    fused = all(p.device.type == "cpu" and p.is_floating_point() for p in decay + no_decay)
    return torch.optim.AdamW(
        [
            {"params": decay, "weight_decay": config.weight_decay},
            {"params": no_decay, "weight_decay": 0.0},
        ],
        lr=config.lr,
        fused=fused or None,
    )


def lr_factor(step: int, progress: float, config: TrainConfig) -> float:
    """Multiplier of the base learning rate: linear warmup over the first `warmup_steps`
    steps times a cosine from 1 to `min_lr_ratio` over the run's progress."""
    warmup = min(1.0, (step + 1) / config.warmup_steps) if config.warmup_steps > 0 else 1.0
    cosine = 0.5 * (1 + math.cos(math.pi * progress))
    return warmup * (config.min_lr_ratio + (1 - config.min_lr_ratio) * cosine)


def fit(
    model: N2MNet,
    batches: Iterable[Batch],
    loss_config: LossConfig | None = None,
    train_config: TrainConfig | None = None,
    optimizer: torch.optim.Optimizer | None = None,
    start_step: int = 0,
    teacher: Teacher | None = None,
) -> FitResult:
    """Train `model` in place on `batches` until the schedule ends or the batches run out.

    The schedule is `max_steps` long. With `max_time_s`, the step rate is measured over
    the `_RATE_PROBE_STEPS` steps after the first (which pays one-off set-up costs); if
    the rest of the run would overrun the cap, the schedule is shortened once to the
    steps that fit, so a time-capped run still warms up, releases the covariance and
    anneals. Otherwise the run is deterministic. `max_time_s` also stops the run as a hard
    limit. `start_step` resumes a run (with its restored `optimizer`). A step whose loss
    or gradient norm is not finite is skipped (no update) and counted. With a `teacher`
    (`n2m.distill`), its mixture for every batch enters the loss's distillation term; its
    forward passes are timed in each step's `teacher_s`.
    """
    loss_config = loss_config or LossConfig()
    train_config = train_config or TrainConfig()
    model.train()
    optimizer = optimizer or make_optimizer(model, train_config)
    result = FitResult(scheduled_steps=train_config.max_steps)
    max_time_s = train_config.max_time_s
    t0 = time.perf_counter()
    t_probe = t0
    step = start_step
    for batch in batches:
        t_step = time.perf_counter()
        if step >= result.scheduled_steps or (max_time_s is not None and t_step - t0 >= max_time_s):
            break
        progress = step / result.scheduled_steps
        factor = lr_factor(step, progress, train_config)
        for group in optimizer.param_groups:
            group["lr"] = train_config.lr * factor
        fixed = progress < train_config.fixed_covariance_fraction
        with torch.autocast(
            device_type=batch.points.device.type,
            dtype=torch.bfloat16,
            enabled=train_config.bf16_autocast,
        ):
            t_teacher = time.perf_counter()
            target = None if teacher is None else teacher(batch.points, batch.groups)
            teacher_s = time.perf_counter() - t_teacher
            params = model(batch.points, batch.groups, fixed_covariance=fixed)
        loss, terms = n2m_loss(params, batch.poses, loss_config, batch.rollouts, target)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        max_norm = train_config.grad_clip_norm if train_config.grad_clip_norm else math.inf
        grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), max_norm)
        if not (torch.isfinite(loss) and torch.isfinite(grad_norm)):
            result.skipped_steps += 1
        else:
            optimizer.step()
        t_end = time.perf_counter()
        record = {k: float(v) for k, v in terms.items()}
        record.update(
            lr=train_config.lr * factor,
            grad_norm=float(grad_norm),
            step_s=t_end - t_step,
            progress=progress,
        )
        if teacher is not None:
            record["teacher_s"] = teacher_s
        result.history.append(record)
        step += 1
        done = step - start_step
        if max_time_s is not None and done == 1:
            t_probe = t_end
        if max_time_s is not None and done == 1 + _RATE_PROBE_STEPS:
            rate_s = (t_end - t_probe) / _RATE_PROBE_STEPS
            fitting_steps = step + int((max_time_s - (t_end - t0)) / max(rate_s, 1e-9))
            result.scheduled_steps = max(step, min(result.scheduled_steps, fitting_steps))
    result.steps = step - start_step
    result.seconds = time.perf_counter() - t0
    return result
