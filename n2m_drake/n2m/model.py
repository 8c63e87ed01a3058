"""The N2M network (encoder + GMM head), its config, and checkpoints.

A checkpoint is one `torch.save` file holding the model config as a plain dict, the
state dict and a caller's `extra` dict (epoch, metrics, optimizer state...; plain
containers, numbers, strings and tensors only, since loading uses `weights_only=True`).
Writes are atomic (temp file in the same folder + `os.replace`), so a crash never leaves
a half-written checkpoint under the final name.
"""

from __future__ import annotations

import dataclasses
import io
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from n2m_drake.cli import UserError
from n2m_drake.n2m.encoders import (
    EncoderConfig,
    PointBertConfig,
    encoder_config_from_dict,
    encoder_config_to_dict,
    make_encoder,
)
from n2m_drake.n2m.gmm import GMMHead, GMMHeadConfig, GMMParams
from n2m_drake.n2m.grouping import CloudGroups, FpsConfig, GroupLevel, group_batch
from n2m_drake.runs import flatten_dict, write_atomic

CHECKPOINT_FORMAT = "n2m_drake.n2m.checkpoint"
CHECKPOINT_VERSION = 1


@dataclass(frozen=True)
class ModelConfig:
    """Encoder (any registered encoder config) + GMM head."""

    encoder: EncoderConfig = field(default_factory=PointBertConfig)
    head: GMMHeadConfig = field(default_factory=GMMHeadConfig)

    def to_dict(self) -> dict[str, Any]:
        """Plain-dict form (what checkpoints and run directories store)."""
        return {
            "encoder": encoder_config_to_dict(self.encoder),
            "head": dataclasses.asdict(self.head),
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> ModelConfig:
        """Inverse of `to_dict`; raises ValueError/TypeError on unknown names or fields."""
        head = {k: tuple(v) if isinstance(v, list) else v for k, v in data["head"].items()}
        return cls(encoder=encoder_config_from_dict(data["encoder"]), head=GMMHeadConfig(**head))


class N2MNet(nn.Module):
    """XYZRGB cloud (B, N, 6) + grouping indices -> GMMParams over the base pose (x, y, θ).

    Poses and clouds are in the robot (base) frame of the observation.
    """

    def __init__(self, encoder_cfg: EncoderConfig, head_cfg: GMMHeadConfig) -> None:
        super().__init__()
        self.encoder = make_encoder(encoder_cfg)
        self.head = GMMHead(self.encoder.out_dim, head_cfg)

    @property
    def config(self) -> ModelConfig:
        return ModelConfig(encoder=self.encoder.config, head=self.head.config)

    def grouping_levels(self) -> tuple[GroupLevel, ...]:
        """The grouping levels the encoder expects (compute with `grouping.group_batch`)."""
        return self.encoder.grouping_levels()

    def group(self, clouds: Sequence[np.ndarray], fps: FpsConfig | None = None) -> CloudGroups:
        """Torch grouping indices for a list of (N, >=3) clouds (numpy FPS + kNN)."""
        fps = fps or FpsConfig()
        device = next(self.parameters()).device
        return group_batch(clouds, self.grouping_levels(), fps).to_torch(device)

    def forward(
        self, points: Tensor, groups: CloudGroups, fixed_covariance: bool = False
    ) -> GMMParams:
        """The mixture for each cloud; `fixed_covariance` as in `GMMHead.forward`."""
        return self.head(self.encoder(points, groups), fixed_covariance=fixed_covariance)


def build_model(config: ModelConfig, seed: int = 0) -> N2MNet:
    """A freshly initialised N2MNet, identical for the same (config, seed).

    Initialisation draws from a forked RNG, so torch's global RNG state is left as it was.
    """
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return N2MNet(config.encoder, config.head)


class CheckpointError(UserError, RuntimeError):
    """A checkpoint file is unreadable, malformed, or does not fit the expected model."""


class CheckpointNotFoundError(CheckpointError, FileNotFoundError):
    """No checkpoint file at the path."""


class CheckpointConfigMismatchError(CheckpointError):
    """The checkpoint's model config differs from the expected one."""


@dataclass
class LoadedCheckpoint:
    """What `load_checkpoint` returns: the model (in eval mode), its config and `extra`."""

    model: N2MNet
    config: ModelConfig
    extra: dict[str, Any]


def save_checkpoint(
    path: str | os.PathLike,
    model: N2MNet,
    config: ModelConfig,
    extra: Mapping[str, Any] | None = None,
) -> Path:
    """Atomically write `model`'s weights, `config` and `extra` to `path`; returns the path.

    Raises ValueError when `config` is not the model's own config.
    """
    if config != model.config:
        raise ValueError(
            "save_checkpoint: config does not describe the model: "
            + _describe_differences(config.to_dict(), model.config.to_dict(), "the model has")
        )
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "model_config": config.to_dict(),
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "extra": dict(extra or {}),
    }
    buffer = io.BytesIO()
    torch.save(payload, buffer)
    write_atomic(path, buffer.getvalue())
    return path


def load_checkpoint(
    path: str | os.PathLike,
    expected_config: ModelConfig | None = None,
    map_location: str | torch.device = "cpu",
) -> LoadedCheckpoint:
    """Load a checkpoint written by `save_checkpoint`.

    Raises CheckpointNotFoundError (a FileNotFoundError) if `path` is no file, CheckpointError
    if the file is corrupt, truncated, not an N2M checkpoint or its weights do not fit its
    config, and
    CheckpointConfigMismatchError (naming the differing fields) if `expected_config` is
    given and differs from the checkpoint's config.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointNotFoundError(f"no checkpoint at {path}")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # torch raises several types (KeyError for garbage, …)
        # torch's own text runs over several lines; it stays in the exception's cause.
        raise CheckpointError(f"{path} is not a readable checkpoint (corrupt or truncated?)") from e
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path} is not an N2M checkpoint (format tag missing)")
    if payload.get("version") != CHECKPOINT_VERSION:
        raise CheckpointError(
            f"{path} has checkpoint version {payload.get('version')}, "
            f"this code reads version {CHECKPOINT_VERSION}"
        )
    try:
        config = ModelConfig.from_dict(payload["model_config"])
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{path} holds an invalid model config: {e}") from e
    if expected_config is not None and config != expected_config:
        raise CheckpointConfigMismatchError(
            f"{path} was trained with a different model config: "
            + _describe_differences(expected_config.to_dict(), config.to_dict())
        )
    model = build_model(config)
    try:
        model.load_state_dict(payload["state_dict"], strict=True)
    except (KeyError, RuntimeError) as e:
        raise CheckpointError(f"{path}: weights do not fit the stored config: {e}") from e
    model.eval()
    return LoadedCheckpoint(model=model, config=config, extra=dict(payload.get("extra", {})))


def _describe_differences(
    expected: Mapping[str, Any], actual: Mapping[str, Any], actual_label: str = "checkpoint has"
) -> str:
    e, a = flatten_dict(expected), flatten_dict(actual)
    diffs = [
        f"{k}: expected {e.get(k, '<missing>')!r}, {actual_label} {a.get(k, '<missing>')!r}"
        for k in sorted(set(e) | set(a))
        if e.get(k) != a.get(k)
    ]
    return "; ".join(diffs) if diffs else "(no field differs)"
