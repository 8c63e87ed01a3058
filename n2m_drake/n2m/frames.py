"""Test-time frames of N2M inference (`InferenceConfig.num_frames`): the same draws expressed
in base frames displaced from B, whose predictions are mapped back to B and averaged."""

from __future__ import annotations

import numpy as np
import torch

from n2m_drake.n2m.data.augment import se2_apply, se2_inverse
from n2m_drake.n2m.grouping import CloudGroups


def frames_B(num_frames: int, radius_m: float, yaw_deg: float) -> np.ndarray:
    """X_BF (num_frames, 3) of `InferenceConfig.num_frames`: B itself, then frames whose origins
    are evenly spaced on the circle of `radius_m` about B's (the first on B's +x axis) and
    whose yaws alternate +`yaw_deg`, −`yaw_deg`: with an even number (≥ 2) of displaced
    frames the offsets sum to zero, so the set is centred on B."""
    k = np.arange(num_frames - 1)
    phi = 2.0 * np.pi * k / max(num_frames - 1, 1)
    displaced = np.stack(
        [radius_m * np.cos(phi), radius_m * np.sin(phi), np.radians(yaw_deg) * (1 - 2 * (k % 2))],
        axis=-1,
    )
    return np.concatenate([np.zeros((1, 3)), displaced])


def in_frames(
    points: np.ndarray, groups: CloudGroups, X_BF: np.ndarray
) -> tuple[np.ndarray, CloudGroups, np.ndarray]:
    """The (D, N, 6) draws, each expressed in every frame of X_BF (F, 3), frame-major:
    (F·D, N, 6); the groups repeated (FPS and kNN depend only on distances), and the pose in
    B of each member's frame (F·D, 3), which maps its prediction back."""
    num_draws = len(points)
    out = np.repeat(points[None], len(X_BF), axis=0)  # (F, D, N, 6)
    for k, X_FB in enumerate(se2_inverse(X_BF)):
        out[k, ..., :3] = se2_apply(X_FB, points[..., :3]).reshape(points[..., :3].shape)
    members = torch.arange(len(X_BF) * num_draws) % num_draws
    return (
        out.reshape(len(X_BF) * num_draws, *points.shape[1:]),
        groups.index(members),
        np.repeat(X_BF, num_draws, axis=0).astype(np.float32),
    )
