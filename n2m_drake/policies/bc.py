"""Behaviour cloning: the dataset over a demo directory, augmentation and the training loop.

- Data: successful episodes of a demo directory (`demos.load_demos`); a corrupt or
  invalid episode is skipped with a warning (``strict`` raises `DemoFormatError`).
  Episodes are split into train/val *by episode*; normalization statistics come from
  the training split only. Sample t of an episode is (image_t, proprio_t) ->
  actions[t : t + H], padded past the episode end and masked out of the loss.
- Augmentation (training only): a random image shift of up to ``shift_px`` px (design
  §4: ≤ ±1 px; replicate padding) and an optional brightness/contrast/colour jitter.
- Loop: AdamW (decay on weight matrices), linear warmup + cosine decay, gradient-norm
  clipping, validation per epoch, ``checkpoint_last.pt`` (with optimizer state, for
  resuming) and ``checkpoint_best.pt`` (lowest validation loss) written atomically
  each epoch, ``metrics.json`` rewritten each epoch.
- Determinism: the network init uses ``seed``; epoch e shuffles, augments and drops
  out from generators seeded by (seed, e), so a resumed run equals an uninterrupted one.
  ``max_minutes`` stops a run early (cleanly, keeping the best checkpoint); a run that
  stopped on time is not reproducible bit for bit, and its metrics say so.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812 (the usual torch alias)
from torch import Tensor, nn
from tqdm import tqdm

from n2m_drake.policies.demos import (
    DemoFormatError,
    DemoWriter,
    Episode,
    load_demos,
    read_manifest,
)
from n2m_drake.policies.learned import (
    ExecutionConfig,
    Normalization,
    prepare_images,
    read_checkpoint,
    save_checkpoint,
)
from n2m_drake.policies.networks import CONTINUOUS_DIM, PolicyConfig, config_to_dict
from n2m_drake.policies.registry import make_network
from n2m_drake.runs import flatten_dict, write_json

CHECKPOINT_LAST = "checkpoint_last.pt"
CHECKPOINT_BEST = "checkpoint_best.pt"
METRICS = "metrics.json"
CONFIG = "config.json"
# Train settings a resumed run may change (they do not alter what one epoch computes).
RESUMABLE_CHANGES = ("epochs", "max_minutes", "progress")


@dataclass(frozen=True)
class TrainConfig:
    """BC optimisation and data settings.

    Attributes:
        epochs: passes over the training split (also the LR schedule's length).
        batch_size, lr, weight_decay: AdamW.
        warmup_steps: linear warmup, then cosine decay to ``min_lr_ratio``·lr.
        grad_clip_norm: global gradient-norm clip.
        val_fraction: share of episodes held out (at least one each side).
        shift_px: random image shift of up to ±shift_px px (0: off).
        color_jitter: brightness/contrast/per-channel gain jitter amplitude (0: off).
        gripper_loss_weight: weight of the gripper BCE against the delta MSE.
        proprio_std_min, action_std_min: floors of the normalization std.
        seed: network init, split, shuffling, augmentation, dropout.
        max_minutes: stop after this much wall time of the call, data loading included
            (None: no limit); the epoch in progress is validated and saved.
        max_episodes: use only the first N successful episodes (None: all).
        max_batches_per_epoch: truncate epochs (debug runs).
        progress: show a tqdm progress bar.
    """

    epochs: int = 60
    batch_size: int = 64
    lr: float = 1e-3
    weight_decay: float = 1e-4
    warmup_steps: int = 200
    min_lr_ratio: float = 0.05
    grad_clip_norm: float = 1.0
    val_fraction: float = 0.1
    shift_px: int = 1
    color_jitter: float = 0.0
    gripper_loss_weight: float = 1.0
    proprio_std_min: float = 1e-2
    action_std_min: float = 1e-4
    seed: int = 0
    max_minutes: float | None = None
    max_episodes: int | None = None
    max_batches_per_epoch: int | None = None
    progress: bool = True


@dataclass
class BCSamples:
    """Flattened steps: images (N, 3, S, S) u8, proprio (N, 6), targets (N, H, 5), mask (N, H)."""

    images: Tensor
    proprio: Tensor
    targets: Tensor
    mask: Tensor

    def __len__(self) -> int:
        return len(self.images)


def load_episodes(
    demos_dir: str | Path,
    task: str | None = None,
    strict: bool = False,
    max_episodes: int | None = None,
) -> tuple[list[Episode], list[str]]:
    """Successful, valid episodes of a demo directory and the reasons others were skipped."""
    manifest = read_manifest(demos_dir)
    if task is not None and manifest["task"] != task:
        raise DemoFormatError(f"{demos_dir}: demos are for task {manifest['task']!r}, not {task!r}")
    episodes, errors = load_demos(demos_dir, successful_only=True, skip_corrupt=not strict)
    valid = []
    for episode in episodes:
        problem = _episode_problem(episode)
        if problem is None:
            valid.append(episode)
        elif strict:
            raise DemoFormatError(f"{demos_dir}: episode with seed {episode.seed}: {problem}")
        else:
            errors.append(f"{demos_dir}: episode with seed {episode.seed}: {problem}")
    for error in errors:
        warnings.warn(f"skipping episode: {error}", stacklevel=2)
    if max_episodes is not None:
        valid = valid[:max_episodes]
    if len(valid) < 2:
        raise DemoFormatError(
            f"{demos_dir}: {len(valid)} usable successful episodes; BC needs at least 2 "
            "(one for training, one for validation)"
        )
    return valid, errors


def _episode_problem(episode: Episode) -> str | None:
    if episode.num_steps == 0:
        return "no steps"
    if episode.images.dtype != np.uint8:
        return f"images must be uint8, got {episode.images.dtype}"
    if not (np.all(np.isfinite(episode.proprio)) and np.all(np.isfinite(episode.actions))):
        return "non-finite proprio or actions"
    if not np.all(np.isin(episode.actions[:, CONTINUOUS_DIM], (0.0, 1.0))):
        return "gripper_close labels must be 0 or 1"
    return None


def split_episodes(num: int, val_fraction: float, seed: int) -> tuple[list[int], list[int]]:
    """Seeded episode split; at least one episode on each side."""
    order = np.random.default_rng([seed, 1]).permutation(num)
    num_val = min(max(1, round(val_fraction * num)), num - 1)
    return sorted(order[num_val:].tolist()), sorted(order[:num_val].tolist())


def build_samples(episodes: list[Episode], image_size: int, chunk_size: int) -> BCSamples:
    """Every step of every episode, with its H-step action chunk and padding mask."""
    images, proprio, targets, mask = [], [], [], []
    for ep in episodes:
        T = ep.num_steps
        images.append(prepare_images(ep.images, image_size))
        proprio.append(torch.from_numpy(ep.proprio.astype(np.float32)))
        idx = np.arange(T)[:, None] + np.arange(chunk_size)[None]
        targets.append(torch.from_numpy(ep.actions.astype(np.float32)[np.minimum(idx, T - 1)]))
        mask.append(torch.from_numpy(idx < T))
    return BCSamples(torch.cat(images), torch.cat(proprio), torch.cat(targets), torch.cat(mask))


def fit_normalization(episodes: list[Episode], config: TrainConfig) -> Normalization:
    return Normalization.fit(
        np.concatenate([e.proprio for e in episodes]),
        np.concatenate([e.actions for e in episodes]),
        proprio_std_min=config.proprio_std_min,
        action_std_min=config.action_std_min,
    )


def augment(
    images: Tensor, generator: torch.Generator, shift_px: int, color_jitter: float
) -> Tensor:
    """Random shift (replicate padding) and colour jitter of (B, 3, S, S) floats in [0, 1]."""
    B, _, S, _ = images.shape
    if shift_px > 0:
        padded = F.pad(images, (shift_px,) * 4, mode="replicate")
        offsets = torch.randint(0, 2 * shift_px + 1, (2, B), generator=generator)
        rows = (offsets[0][:, None] + torch.arange(S))[:, None, :, None]
        cols = (offsets[1][:, None] + torch.arange(S))[:, None, None, :]
        images = padded[
            torch.arange(B)[:, None, None, None], torch.arange(3)[:, None, None], rows, cols
        ]
    if color_jitter > 0:
        u = (torch.rand(3, B, generator=generator) * 2 - 1) * color_jitter
        gain = (1 + torch.rand(B, 3, generator=generator).sub(0.5).mul(color_jitter))[
            ..., None, None
        ]
        mean = images.mean(dim=(1, 2, 3), keepdim=True)
        images = (images - mean) * (1 + u[1]).view(B, 1, 1, 1) + mean  # contrast
        images = images * (1 + u[0]).view(B, 1, 1, 1) * gain  # brightness, colour balance
        images = images.clamp(0, 1)
    return images


def bc_loss(
    outputs: Tensor,
    targets: Tensor,
    mask: Tensor,
    normalization: Normalization,
    gripper_loss_weight: float,
) -> dict[str, Tensor]:
    """Masked MSE of the normalized deltas + weighted gripper BCE; also gripper accuracy."""
    m = mask.float()
    denom = m.sum().clamp(min=1)
    target_norm = normalization.normalize_actions(targets[..., :CONTINUOUS_DIM])
    mse = ((outputs[..., :CONTINUOUS_DIM] - target_norm) ** 2).mean(-1)
    logits, labels = outputs[..., CONTINUOUS_DIM], targets[..., CONTINUOUS_DIM]
    bce = F.binary_cross_entropy_with_logits(logits, labels, reduction="none")
    accuracy = ((logits >= 0) == (labels >= 0.5)).float()
    mse, bce = (mse * m).sum() / denom, (bce * m).sum() / denom
    return {
        "loss": mse + gripper_loss_weight * bce,
        "mse": mse,
        "bce": bce,
        "gripper_acc": (accuracy * m).sum() / denom,
    }


def lr_factor(step: int, total_steps: int, config: TrainConfig) -> float:
    if step < config.warmup_steps:
        return (step + 1) / config.warmup_steps
    progress = min(1.0, (step - config.warmup_steps) / max(1, total_steps - config.warmup_steps))
    return config.min_lr_ratio + (1 - config.min_lr_ratio) * 0.5 * (
        1 + math.cos(math.pi * progress)
    )


def make_optimizer(network: nn.Module, config: TrainConfig) -> torch.optim.AdamW:
    decay = [p for p in network.parameters() if p.ndim >= 2]
    no_decay = [p for p in network.parameters() if p.ndim < 2]
    groups = [
        {"params": decay, "weight_decay": config.weight_decay},
        {"params": no_decay, "weight_decay": 0.0},
    ]
    return torch.optim.AdamW(groups, lr=config.lr)


def _batch(samples: BCSamples, idx: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    return (
        samples.images[idx].float() / 255,
        samples.proprio[idx],
        samples.targets[idx],
        samples.mask[idx],
    )


@torch.no_grad()
def evaluate(
    network: nn.Module, samples: BCSamples, normalization: Normalization, config: TrainConfig
) -> dict[str, float]:
    """Sample-weighted mean of the `bc_loss` terms over a split (eval mode, no augmentation)."""
    network.eval()
    totals: dict[str, float] = {}
    weight = 0.0
    for start in range(0, len(samples), 256):
        images, proprio, targets, mask = _batch(
            samples, torch.arange(start, min(start + 256, len(samples)))
        )
        terms = bc_loss(
            network(images, normalization.normalize_proprio(proprio)), targets, mask,
            normalization, config.gripper_loss_weight,
        )  # fmt: skip
        w = float(mask.sum())
        for k, v in terms.items():
            totals[k] = totals.get(k, 0.0) + float(v) * w
        weight += w
    return {k: v / weight for k, v in totals.items()}


def _check_resume(run_dir: Path, resolved: dict[str, Any]) -> None:
    try:
        stored = json.loads((run_dir / CONFIG).read_text())
    except (FileNotFoundError, json.JSONDecodeError) as e:
        raise ValueError(f"{run_dir}: cannot resume, no readable {CONFIG} ({e})") from e
    ignore = {f"train.{k}" for k in RESUMABLE_CHANGES} | {"skipped_episodes", "torch_version"}
    flat_new, flat_old = flatten_dict(resolved), flatten_dict(stored)
    keys = (flat_new.keys() | flat_old.keys()) - ignore
    changed = sorted(k for k in keys if flat_new.get(k) != flat_old.get(k))
    if changed:
        raise ValueError(f"{run_dir}: cannot resume, the config changed in {changed}")


def epoch_seed(seed: int, epoch: int) -> int:
    return int(np.random.SeedSequence([seed, epoch]).generate_state(1)[0])


@dataclass
class TrainResult:
    run_dir: Path
    metrics: list[dict[str, Any]]
    best_val_loss: float
    stopped: str  # "epochs" | "max_minutes"


def train_bc(
    *,
    task: str,
    policy_name: str,
    policy_config: PolicyConfig,
    demos_dir: str | Path,
    run_dir: str | Path,
    config: TrainConfig,
    execution: ExecutionConfig | None = None,
    resume: bool = False,
    strict: bool = False,
) -> TrainResult:
    """Trains ``policy_name`` on ``demos_dir``; writes checkpoints and metrics to ``run_dir``.

    With ``resume`` it continues from ``run_dir/checkpoint_last.pt`` (same config).
    """
    run_dir = Path(run_dir)
    t_start = time.monotonic()
    episodes, skipped = load_episodes(
        demos_dir, task, strict=strict, max_episodes=config.max_episodes
    )
    train_idx, val_idx = split_episodes(len(episodes), config.val_fraction, config.seed)
    train_eps = [episodes[i] for i in train_idx]
    normalization = fit_normalization(train_eps, config)
    H = policy_config.chunk_size
    train_set = build_samples(train_eps, policy_config.image_size, H)
    val_set = build_samples([episodes[i] for i in val_idx], policy_config.image_size, H)

    resolved = {
        "task": task,
        "policy": policy_name,
        "policy_config": config_to_dict(policy_config),
        "execution": dataclasses.asdict(execution or ExecutionConfig()),
        "train": dataclasses.asdict(config),
        "demos": str(Path(demos_dir).resolve()),
        "train_episode_seeds": [episodes[i].seed for i in train_idx],
        "val_episode_seeds": [episodes[i].seed for i in val_idx],
        "skipped_episodes": skipped,
        "num_train_samples": len(train_set),
        "num_val_samples": len(val_set),
        "torch_version": torch.__version__,
    }
    del episodes, train_eps  # the samples hold what training needs (halves peak memory)
    if resume:
        _check_resume(run_dir, resolved)
    write_json(run_dir / CONFIG, resolved)

    torch.manual_seed(config.seed)
    network = make_network(policy_name, policy_config)
    optimizer = make_optimizer(network, config)
    batches = math.ceil(len(train_set) / config.batch_size)
    if config.max_batches_per_epoch is not None:
        batches = min(batches, config.max_batches_per_epoch)
    total_steps = config.epochs * batches

    metrics: list[dict[str, Any]] = []
    start_epoch, step, best_val, wall_before, samples_seen = 0, 0, math.inf, 0.0, 0
    if resume:
        payload = read_checkpoint(run_dir / CHECKPOINT_LAST)
        network.load_state_dict(payload["state_dict"])
        optimizer.load_state_dict(payload["extra"]["optimizer"])
        metrics = payload["extra"]["metrics"]
        start_epoch, step = payload["extra"]["epoch"] + 1, payload["extra"]["step"]
        best_val, wall_before = payload["extra"]["best_val_loss"], payload["extra"]["train_wall_s"]
        samples_seen = payload["extra"]["samples_seen"]

    def save(path: Path, epoch: int, with_optimizer: bool) -> None:
        extra = {
            "epoch": epoch, "step": step, "samples_seen": samples_seen, "metrics": metrics,
            "best_val_loss": best_val,
            "train_wall_s": wall_before + time.monotonic() - t_start,
        }  # fmt: skip
        if with_optimizer:
            extra["optimizer"] = optimizer.state_dict()
        save_checkpoint(
            path, policy_name=policy_name, network=network, normalization=normalization,
            execution=execution, task=task, extra=extra,
        )  # fmt: skip

    stopped = "epochs"
    deadline = None if config.max_minutes is None else t_start + 60 * config.max_minutes
    bar = tqdm(
        total=total_steps, initial=step, desc=f"bc {policy_name}", disable=not config.progress,
        dynamic_ncols=True,
    )  # fmt: skip
    for epoch in range(start_epoch, config.epochs):
        t_epoch = time.monotonic()
        s = epoch_seed(config.seed, epoch)
        generator = torch.Generator().manual_seed(s)
        torch.manual_seed(s)  # dropout
        order = torch.randperm(len(train_set), generator=generator)
        network.train()
        train_loss, seen = 0.0, 0
        for b in range(batches):
            idx = order[b * config.batch_size : (b + 1) * config.batch_size]
            images, proprio, targets, mask = _batch(train_set, idx)
            images = augment(images, generator, config.shift_px, config.color_jitter)
            for group in optimizer.param_groups:
                group["lr"] = config.lr * lr_factor(step, total_steps, config)
            outputs = network(images, normalization.normalize_proprio(proprio))
            terms = bc_loss(outputs, targets, mask, normalization, config.gripper_loss_weight)
            loss = terms["loss"]
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            nn.utils.clip_grad_norm_(network.parameters(), config.grad_clip_norm)
            optimizer.step()
            step += 1
            loss_value = float(loss.detach())
            train_loss += loss_value * len(idx)
            seen += len(idx)
            samples_seen += len(idx)
            bar.update(1)
            bar.set_postfix(epoch=epoch, loss=f"{loss_value:.4f}")
            if deadline is not None and time.monotonic() > deadline:
                stopped = "max_minutes"
                break
        val = evaluate(network, val_set, normalization, config)
        metrics.append(
            {
                "epoch": epoch,
                "step": step,
                "train_loss": train_loss / max(seen, 1),
                **{f"val_{k}": v for k, v in val.items()},
                "lr": optimizer.param_groups[0]["lr"],
                "epoch_time_s": time.monotonic() - t_epoch,
                "samples_seen": samples_seen,
                "complete": stopped == "epochs",
            }
        )
        if val["loss"] < best_val:
            best_val = val["loss"]
            save(run_dir / CHECKPOINT_BEST, epoch, with_optimizer=False)
        save(run_dir / CHECKPOINT_LAST, epoch, with_optimizer=True)
        write_json(
            run_dir / METRICS, {"epochs": metrics, "best_val_loss": best_val, "stopped": stopped}
        )
        if stopped != "epochs":
            break
    bar.close()
    return TrainResult(run_dir, metrics, best_val, stopped)


def write_synthetic_demos(
    root: str | Path,
    num_episodes: int,
    num_steps: int = 60,
    image_size: int = 96,
    task: str = "synthetic",
    seed: int = 0,
) -> Path:
    """A demo directory whose expert is a known function of the image and the proprio.

    Each episode shows a bright square at a random place on a dim noisy background; the
    square's centre (u, v) ∈ [-1, 1]² sets a target p* = (0.5 + 0.15 v, 0.15 u, 0.1) m.
    The TCP starts near (0.45, 0, 0.2) and the expert action is
    clip(0.25 (p* - p), ±0.02 m), dyaw = -0.3 yaw, gripper_close = 1 within 3 cm of p*.
    The TCP follows the action with 2 mm noise, so a policy must read both inputs.
    Used by the tests and the sanity check; not a manipulation task.
    """
    rng = np.random.default_rng(seed)
    writer = DemoWriter(root, task, metadata={"synthetic": True})
    side = max(2, image_size // 12)
    for index in range(num_episodes):
        image = rng.integers(10, 40, (image_size, image_size, 3)).astype(np.uint8)
        r0, c0 = rng.integers(0, image_size - side, 2)
        image[r0 : r0 + side, c0 : c0 + side] = (230, 200, 60)
        u, v = (np.array([c0, r0]) + side / 2) / image_size * 2 - 1
        target = np.array([0.5 + 0.15 * v, 0.15 * u, 0.1])
        p = np.array([0.45, 0.0, 0.2]) + rng.normal(0, 0.02, 3)
        yaw, width = rng.normal(0, 0.1), 0.08
        proprio, actions = [], []
        for _ in range(num_steps):
            proprio.append([*p, np.cos(yaw), np.sin(yaw), width])
            d = np.clip(0.25 * (target - p), -0.02, 0.02)
            dyaw = -0.3 * yaw
            close = float(np.linalg.norm(target - p) < 0.03)
            actions.append([*d, dyaw, close])
            p = p + d + rng.normal(0, 0.002, 3)
            yaw += dyaw
            width = 0.02 if close else 0.08
        episode = Episode(
            images=np.repeat(image[None], num_steps, axis=0),
            proprio=np.asarray(proprio, np.float32),
            actions=np.asarray(actions, np.float32),
            X_WB=np.zeros(3),
            seed=int(seed * 100_000 + index),
            success=True,
        )
        writer.add(index, episode)
    return Path(root)
