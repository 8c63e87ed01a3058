"""A trained BC network as a rollout policy, its normalization, and checkpoint files.

`LearnedPolicy.act(obs)` takes one 10 Hz observation ``{"image": (H, W, 3) uint8 RGB,
"proprio": (6,) PROPRIO_NAMES}`` and returns a (5,) float32 action (ACTION_NAMES) with
the gripper command in {0, 1}. Networks predict a chunk of H actions per step; how a
chunk becomes one action is an `ExecutionConfig`:

- ``"ensemble"`` (default; ACT's temporal ensembling): the network runs every step; the
  action for step t averages every stored chunk's prediction for t with weights
  exp(-decay * i), i = 0 for the *oldest* prediction. The gripper probabilities are
  averaged the same way, then thresholded at 0.5.
- ``"receding"``: run the network, execute the first ``receding_steps`` actions of the
  chunk open-loop, then run it again.

With H = 1 both are plain closed-loop BC. `reset()` clears the chunk buffer and the
step counter; call it at the start of every episode.

A checkpoint is one `torch.save` dict (loaded with ``weights_only=True``) holding the
policy name, its network config as a plain dict, the state dict, the normalization,
the execution rule, the task and a caller's ``extra`` (epoch, metrics, optimizer...).
Writes are atomic (temp file + `os.replace`).
"""

from __future__ import annotations

import dataclasses
import io
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812 (the usual torch alias)
from torch import Tensor, nn

from n2m_drake.cli import UserError
from n2m_drake.policies.demos import PROPRIO_NAMES
from n2m_drake.policies.networks import CONTINUOUS_DIM, config_to_dict
from n2m_drake.runs import write_atomic

CHECKPOINT_FORMAT = "n2m_drake.policies.checkpoint"
CHECKPOINT_VERSION = 1
EXECUTION_MODES = ("ensemble", "receding")


class CheckpointError(UserError, ValueError):
    """A policy checkpoint is missing, corrupt, of another version, or does not match."""


def prepare_images(images: np.ndarray | Tensor, size: int) -> Tensor:
    """(N, H, W, 3) uint8 RGB -> (N, 3, size, size) uint8, resized (area/bilinear).

    Training data and rollout observations both go through this, so they match exactly.
    """
    x = torch.as_tensor(images)
    if x.dtype != torch.uint8 or x.ndim != 4 or x.shape[-1] != 3:
        raise ValueError(f"images must be (N, H, W, 3) uint8, got {tuple(x.shape)} {x.dtype}")
    x = x.permute(0, 3, 1, 2)
    if x.shape[-2:] == (size, size):
        return x.contiguous()
    shrink = x.shape[-2] >= size and x.shape[-1] >= size
    y = F.interpolate(
        x.float(),
        size=(size, size),
        mode="area" if shrink else "bilinear",
        align_corners=None if shrink else False,
    )
    return y.round_().clamp_(0, 255).to(torch.uint8)


@dataclass
class Normalization:
    """Per-dimension mean/std of proprio (6,) and the continuous actions (4,).

    The gripper command is a {0, 1} label (BCE on a logit) and is not normalized.
    """

    proprio_mean: np.ndarray
    proprio_std: np.ndarray
    action_mean: np.ndarray
    action_std: np.ndarray

    @classmethod
    def fit(
        cls,
        proprio: np.ndarray,
        actions: np.ndarray,
        proprio_std_min: float = 1e-2,
        action_std_min: float = 1e-4,
    ) -> Normalization:
        """Statistics over (N, 6) proprio and (N, 5) actions; std floored (constant dims)."""
        p = np.asarray(proprio, np.float64)
        a = np.asarray(actions, np.float64)[:, :CONTINUOUS_DIM]
        return cls(
            proprio_mean=p.mean(0).astype(np.float32),
            proprio_std=np.maximum(p.std(0), proprio_std_min).astype(np.float32),
            action_mean=a.mean(0).astype(np.float32),
            action_std=np.maximum(a.std(0), action_std_min).astype(np.float32),
        )

    def normalize_proprio(self, proprio: Tensor) -> Tensor:
        return (proprio - torch.from_numpy(self.proprio_mean)) / torch.from_numpy(self.proprio_std)

    def normalize_actions(self, continuous: Tensor) -> Tensor:
        return (continuous - torch.from_numpy(self.action_mean)) / torch.from_numpy(self.action_std)

    def denormalize_actions(self, continuous: Tensor) -> Tensor:
        return continuous * torch.from_numpy(self.action_std) + torch.from_numpy(self.action_mean)

    def to_dict(self) -> dict[str, Tensor]:
        return {k: torch.from_numpy(np.array(v)) for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Normalization:
        norm = cls(**{k: np.asarray(v, dtype=np.float32) for k, v in data.items()})
        for name, n in (("proprio", len(PROPRIO_NAMES)), ("action", CONTINUOUS_DIM)):
            for stat in ("mean", "std"):
                if getattr(norm, f"{name}_{stat}").shape != (n,):
                    raise ValueError(f"normalization {name}_{stat} must have shape ({n},)")
        return norm


@dataclass(frozen=True)
class ExecutionConfig:
    """How a predicted chunk becomes one action per step (see module docstring)."""

    mode: str = "ensemble"
    ensemble_decay: float = 0.01
    receding_steps: int = 4

    def __post_init__(self) -> None:
        if self.mode not in EXECUTION_MODES:
            raise ValueError(f"ExecutionConfig.mode: {self.mode!r} not in {EXECUTION_MODES}")
        if self.receding_steps < 1:
            raise ValueError("ExecutionConfig.receding_steps must be >= 1")


class LearnedPolicy:
    """A BC network + normalization + image size + chunk execution rule (`Policy`)."""

    def __init__(
        self,
        name: str,
        network: nn.Module,
        normalization: Normalization,
        execution: ExecutionConfig | None = None,
        metadata: dict[str, Any] | None = None,
    ) -> None:
        self.name = name
        self.network = network.eval()
        self.normalization = normalization
        self.execution = execution or ExecutionConfig()
        self.metadata = metadata or {}
        self.reset()

    @property
    def image_size(self) -> int:
        return self.network.config.image_size

    @property
    def chunk_size(self) -> int:
        return self.network.config.chunk_size

    def reset(self) -> None:
        """Forgets the chunks of the previous episode."""
        self._step = 0
        self._chunks: list[tuple[int, np.ndarray]] = []  # (start step, (H, 5) chunk)

    @torch.inference_mode()
    def predict_chunk(self, obs: Mapping[str, Any]) -> np.ndarray:
        """(H, 5) float64: denormalized deltas and gripper-close *probability*; stateless."""
        image = np.asarray(obs["image"])
        proprio = np.asarray(obs["proprio"], dtype=np.float32)
        if image.dtype != np.uint8 or image.ndim != 3 or image.shape[-1] != 3:
            raise ValueError(
                f'obs["image"] must be (H, W, 3) uint8 RGB, got {image.shape} {image.dtype}'
            )
        if proprio.shape != (len(PROPRIO_NAMES),) or not np.all(np.isfinite(proprio)):
            raise ValueError(
                f'obs["proprio"] must be ({len(PROPRIO_NAMES)},) finite {PROPRIO_NAMES}, '
                f"got {proprio.shape}"
            )
        images = prepare_images(image[None], self.image_size).float() / 255
        p = self.normalization.normalize_proprio(torch.from_numpy(proprio)[None])
        out = self.network(images, p)[0]
        continuous = self.normalization.denormalize_actions(out[:, :CONTINUOUS_DIM])
        gripper = torch.sigmoid(out[:, CONTINUOUS_DIM:])
        return torch.cat([continuous, gripper], dim=1).double().numpy()

    def act(self, obs: Mapping[str, Any]) -> np.ndarray:
        t = self._step
        ex = self.execution
        if ex.mode == "receding":
            k = min(ex.receding_steps, self.chunk_size)
            if not self._chunks or t - self._chunks[-1][0] >= k:
                self._chunks = [(t, self.predict_chunk(obs))]
            start, chunk = self._chunks[-1]
            action = chunk[t - start]
        else:
            self._chunks.append((t, self.predict_chunk(obs)))
            self._chunks = [(s, c) for s, c in self._chunks if t - s < len(c)]  # oldest first
            preds = np.stack([c[t - s] for s, c in self._chunks])
            w = np.exp(-ex.ensemble_decay * np.arange(len(preds)))
            action = (w[:, None] * preds).sum(0) / w.sum()
        self._step += 1
        out = action.astype(np.float32)
        out[CONTINUOUS_DIM] = np.float32(action[CONTINUOUS_DIM] >= 0.5)
        return out


def save_checkpoint(
    path: str | Path,
    *,
    policy_name: str,
    network: nn.Module,
    normalization: Normalization,
    execution: ExecutionConfig | None = None,
    task: str | None = None,
    extra: Mapping[str, Any] | None = None,
) -> None:
    """Atomically writes a checkpoint `read_checkpoint` / `registry.load_policy` accept."""
    payload = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "policy": policy_name,
        "config": config_to_dict(network.config),
        "state_dict": network.state_dict(),
        "normalization": normalization.to_dict(),
        "execution": dataclasses.asdict(execution or ExecutionConfig()),
        "task": task,
        "extra": dict(extra or {}),
    }
    buffer = io.BytesIO()
    torch.save(payload, buffer)
    write_atomic(path, buffer.getvalue())


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    """Loads and checks a checkpoint dict; raises CheckpointError naming the file."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint file not found")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises several types (KeyError for garbage, …)
        # torch's own text runs over several lines; it stays in the exception's cause.
        raise CheckpointError(f"{path}: corrupt or truncated checkpoint") from e
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        found = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
        raise CheckpointError(
            f"{path}: not an n2m_drake policy checkpoint (it holds {found!r}; policies.train "
            "writes policy checkpoints)"
        )
    if payload.get("version") != CHECKPOINT_VERSION:
        raise CheckpointError(
            f"{path}: checkpoint version {payload.get('version')!r}, expected {CHECKPOINT_VERSION}"
        )
    missing = [
        k for k in ("policy", "config", "state_dict", "normalization", "execution")
        if k not in payload
    ]  # fmt: skip
    if missing:
        raise CheckpointError(f"{path}: checkpoint lacks {missing}")
    return payload
