"""Plain-numpy pose metrics of the held-out N2M evaluation (`n2m.evaluate`): poses in a
scene's task frame, distances to successful poses, a mode's spread and a move measured against
it, and a rollout-resampled bootstrap interval of a median."""

from __future__ import annotations

import numpy as np

from n2m_drake.n2m.data.augment import se2_compose, se2_inverse
from n2m_drake.perception.stitch import wrap_angle


def task_frame(rollout) -> np.ndarray:
    """X_WT: the target's position with the reference pose's heading (planar)."""
    reference = np.asarray(rollout.metadata["X_WB_reference"], dtype=np.float64).reshape(-1, 3)
    return np.array([rollout.p_WTarget[0], rollout.p_WTarget[1], reference[0, 2]])


def in_task_frame(rollout, poses_W: np.ndarray) -> np.ndarray:
    return se2_compose(se2_inverse(task_frame(rollout)), np.asarray(poses_W, dtype=np.float64))


def nearest(poses_T: np.ndarray, successes_T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per pose (n, 3): distance (m) to the nearest success (m, 3) and the yaw gap to it (deg)."""
    d = np.linalg.norm(poses_T[:, None, :2] - successes_T[None, :, :2], axis=-1)
    j = d.argmin(axis=1)
    yaw = np.abs(wrap_angle(poses_T[:, 2] - successes_T[j, 2]))
    return d[np.arange(len(d)), j], np.degrees(yaw)


def pose_errors(rollout, chosen_W, all_success_T, reference_W) -> dict:
    """Distances of a chosen pose (and of its two references) as in the module docstring."""
    chosen_T = in_task_frame(rollout, chosen_W[None])
    label_T = in_task_frame(rollout, rollout.X_WB[None])
    refs_T = in_task_frame(rollout, reference_W)
    nearest_ref = int(np.argmin(np.linalg.norm(refs_T[:, :2] - label_T[:, :2], axis=1)))
    row = {}
    for name, pose_T in (("n2m", chosen_T), ("reference", refs_T[nearest_ref : nearest_ref + 1])):
        d, yaw = nearest(pose_T, all_success_T)
        row[f"{name}_dist_nearest_success_m"] = float(d[0])
        row[f"{name}_yaw_to_nearest_success_deg"] = float(yaw[0])
        row[f"{name}_dist_label_m"] = float(np.linalg.norm(pose_T[0, :2] - label_T[0, :2]))
        row[f"{name}_yaw_to_label_deg"] = float(
            np.degrees(abs(wrap_angle(pose_T[0, 2] - label_T[0, 2])))
        )
    return row


def mode_covariance_W(result, X_WB: np.ndarray) -> np.ndarray:
    """The world-frame position covariance Σ_xy (2, 2) of the mode nearest the chosen pose
    (the heaviest unless a lighter mode's footprint was the free one). The mixture lives in
    the frame of the base pose `X_WB` the cloud was seen from: Σ_W = R Σ_B Rᵀ."""
    nearest = int(np.argmin(np.linalg.norm(result.means_W[:, :2] - result.X_WB[:2], axis=1)))
    c, s = np.cos(X_WB[2]), np.sin(X_WB[2])
    R = np.array([[c, -s], [s, c]])
    return R @ np.asarray(result.covariances[nearest])[:2, :2] @ R.T


def spread(covariance_W: np.ndarray) -> dict:
    """σ = √(tr Σ / 2) and the spreads along the preference's narrow and long axes (m)."""
    minor, major = np.sqrt(np.maximum(np.linalg.eigvalsh(covariance_W), 0.0))
    return {
        "mode_sigma_m": float(np.sqrt(0.5 * np.trace(covariance_W))),
        "mode_sigma_minor_m": float(minor),
        "mode_sigma_major_m": float(major),
    }


def move_in_spread(move_W: np.ndarray, covariance_W: np.ndarray) -> tuple[float, float]:
    """A position move (2,) measured against a mode's Σ_xy: its Mahalanobis length (a move
    along a long, flat ridge of the preference is short) and its part across the ridge (m,
    along the narrow axis)."""
    _, V = np.linalg.eigh(covariance_W)  # ascending: column 0 is the narrow axis
    mahalanobis = float(np.sqrt(move_W @ np.linalg.solve(covariance_W, move_W)))
    return mahalanobis, float(abs(move_W @ V[:, 0]))


def median_ci95(values, groups=None, resamples: int = 2000, seed: int = 0) -> list[float] | None:
    """A seeded percentile-bootstrap 95 % interval of the median of `values` (None when
    empty). With `groups` (one id per value), whole groups are resampled: the capture-shift
    pairs of one rollout share its scene and are not independent, so resampling pairs alone
    would give too narrow an interval."""
    values = np.asarray(values, dtype=np.float64)
    if len(values) == 0:
        return None
    rng = np.random.default_rng(seed)
    if groups is None:
        medians = np.median(rng.choice(values, (resamples, len(values)), replace=True), axis=1)
    else:
        groups = np.asarray(groups)
        members = [values[groups == g] for g in np.unique(groups)]
        picks = rng.integers(len(members), size=(resamples, len(members)))
        medians = np.array([np.median(np.concatenate([members[i] for i in row])) for row in picks])
    return [float(v) for v in np.percentile(medians, [2.5, 97.5])]


def gap(a_W: np.ndarray, b_W: np.ndarray) -> tuple[float, float]:
    """Position (m) and yaw (deg) between two world poses."""
    return float(np.linalg.norm(a_W[:2] - b_W[:2])), float(
        np.degrees(abs(wrap_angle(a_W[2] - b_W[2])))
    )


def nearest_reference(reference_W: np.ndarray, X_WB: np.ndarray) -> int:
    """The mode of a pose: its nearest reference pose (position)."""
    return int(np.argmin(np.linalg.norm(reference_W[:, :2] - np.asarray(X_WB)[:2], axis=1)))
