"""A synthetic bimodal N2M problem, and a check that training recovers its modes.

Each scene is a floor patch in front of the robot with a box on it, at a random pose
X_RO = (x, y, yaw) in the robot frame R. Its faces have distinct colours (front −x red,
back blue, +y green, −y yellow, top white), so the box's pose is observable. Preferred
base poses are two modes fixed in the object frame (front-left and front-right of the
box, facing it) with unequal weights; a scene's label is one draw from that mixture plus
small noise, expressed in R. A model that learns the task predicts, for a held-out scene,
a two-component GMM whose means are the two modes in R and whose weights are the mode
weights.

    python -m n2m_drake.n2m.synthetic --check     # trains a small model (<= 2 min, 2 cores)

prints the mode errors on held-out scenes as JSON and exits non-zero if the means are not
within 5 cm / 5° or the weights not within 0.1 (mean over held-out scenes). The recipe
(see `CheckConfig`, `fitting.TrainConfig.fixed_covariance_fraction` and
`gmm.GMMHead.initialize_from_poses`): a Point-BERT encoder of 64 groups x 16, dim 64,
depth 2; a k-means start of the mixture; covariances held for the first 70 % of 400
steps at batch 32; a 90 s cap that shortens the schedule on a slow machine.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, replace
from itertools import permutations

import numpy as np
import torch

from n2m_drake.cli import run_main
from n2m_drake.cpu import native_bf16
from n2m_drake.n2m.encoders import PointBertConfig
from n2m_drake.n2m.fitting import Batch, FitResult, TrainConfig, fit
from n2m_drake.n2m.gmm import GMMHeadConfig
from n2m_drake.n2m.grouping import CloudGroups, GroupLevel, group_batch
from n2m_drake.n2m.losses import LossConfig
from n2m_drake.n2m.model import ModelConfig, N2MNet, build_model

_FACE_COLORS = np.array(
    [
        [0.9, 0.1, 0.1],  # −x (front, towards the modes)
        [0.1, 0.2, 0.9],  # +x
        [0.1, 0.8, 0.2],  # +y
        [0.9, 0.8, 0.1],  # −y
        [0.95, 0.95, 0.95],  # top
    ]
)


@dataclass(frozen=True)
class SyntheticConfig:
    """Scene and label distribution (lengths in metres, angles in radians)."""

    num_points: int = 2048
    box_fraction: float = 0.4
    box_size_m: tuple[float, float, float] = (0.3, 0.8, 0.5)
    object_x_range_m: tuple[float, float] = (1.0, 1.6)
    object_y_range_m: tuple[float, float] = (-0.4, 0.4)
    object_yaw_range_rad: tuple[float, float] = (-math.pi / 6, math.pi / 6)
    floor_x_range_m: tuple[float, float] = (0.6, 2.2)
    floor_y_range_m: tuple[float, float] = (-1.0, 1.0)
    mode_positions_O_m: tuple[tuple[float, float], ...] = ((-0.6, 0.3), (-0.6, -0.3))
    mode_weights: tuple[float, ...] = (0.65, 0.35)
    label_std: tuple[float, float, float] = (0.02, 0.02, 0.03)
    point_noise_m: float = 0.003
    color_noise: float = 0.03


def mode_poses_O(config: SyntheticConfig) -> np.ndarray:
    """(K, 3) preferred base poses in the object frame; each faces the object's origin."""
    p = np.asarray(config.mode_positions_O_m, dtype=np.float64)
    return np.concatenate([p, np.arctan2(-p[:, 1], -p[:, 0])[:, None]], axis=1)


def compose_se2(X_AB: np.ndarray, X_BC: np.ndarray) -> np.ndarray:
    """X_AC = X_AB ∘ X_BC for (..., 3) planar poses (x, y, θ); θ wrapped to (−π, π]."""
    c, s = np.cos(X_AB[..., 2]), np.sin(X_AB[..., 2])
    x = X_AB[..., 0] + c * X_BC[..., 0] - s * X_BC[..., 1]
    y = X_AB[..., 1] + s * X_BC[..., 0] + c * X_BC[..., 1]
    th = X_AB[..., 2] + X_BC[..., 2]
    return np.stack([x, y, np.arctan2(np.sin(th), np.cos(th))], axis=-1)


def true_modes_R(X_RO: np.ndarray, config: SyntheticConfig) -> np.ndarray:
    """(n, K, 3) the mixture's mode poses in the robot frame for object poses (n, 3)."""
    return compose_se2(X_RO[:, None, :], mode_poses_O(config)[None])


def make_scene(rng: np.random.Generator, config: SyntheticConfig) -> tuple[np.ndarray, np.ndarray]:
    """One scene: cloud (num_points, 6) float32 in R (xyz, rgb in [0, 1]) and X_RO (3,)."""
    X_RO = np.array(
        [
            rng.uniform(*config.object_x_range_m),
            rng.uniform(*config.object_y_range_m),
            rng.uniform(*config.object_yaw_range_rad),
        ]
    )
    n_box = int(round(config.box_fraction * config.num_points))
    n_floor = config.num_points - n_box
    dx, dy, dz = config.box_size_m

    # Box surface in O (no bottom face), faces drawn by area.
    areas = np.array([dy * dz, dy * dz, dx * dz, dx * dz, dx * dy])
    face = rng.choice(5, size=n_box, p=areas / areas.sum())
    u = rng.uniform(-0.5, 0.5, size=(n_box, 3)) * np.array([dx, dy, dz])
    u[:, 2] += dz / 2
    u[face == 0, 0], u[face == 1, 0] = -dx / 2, dx / 2
    u[face == 2, 1], u[face == 3, 1] = dy / 2, -dy / 2
    u[face == 4, 2] = dz
    box_rgb = _FACE_COLORS[face]

    # Floor in O coordinates, without the patch under the box.
    floor = np.zeros((0, 3))
    while floor.shape[0] < n_floor:
        f = np.zeros((2 * n_floor, 3))
        f[:, 0] = rng.uniform(*config.floor_x_range_m, size=2 * n_floor)
        f[:, 1] = rng.uniform(*config.floor_y_range_m, size=2 * n_floor)
        local = _to_object_frame(f, X_RO)
        keep = (np.abs(local[:, 0]) > dx / 2) | (np.abs(local[:, 1]) > dy / 2)
        floor = np.concatenate([floor, f[keep]])
    floor = floor[:n_floor]
    floor_rgb = np.full((n_floor, 3), 0.5) + rng.normal(0, 0.05, size=(n_floor, 1))

    xyz = np.concatenate([_to_robot_frame(u, X_RO), floor])
    xyz += rng.normal(0, config.point_noise_m, size=xyz.shape)
    rgb = np.concatenate([box_rgb, floor_rgb]) + rng.normal(0, config.color_noise, size=xyz.shape)
    cloud = np.concatenate([xyz, np.clip(rgb, 0, 1)], axis=1)
    return cloud[rng.permutation(cloud.shape[0])].astype(np.float32), X_RO


def _to_robot_frame(p_O: np.ndarray, X_RO: np.ndarray) -> np.ndarray:
    c, s = math.cos(X_RO[2]), math.sin(X_RO[2])
    out = p_O.copy()
    out[:, 0] = X_RO[0] + c * p_O[:, 0] - s * p_O[:, 1]
    out[:, 1] = X_RO[1] + s * p_O[:, 0] + c * p_O[:, 1]
    return out


def _to_object_frame(p_R: np.ndarray, X_RO: np.ndarray) -> np.ndarray:
    c, s = math.cos(X_RO[2]), math.sin(X_RO[2])
    d = p_R[:, :2] - X_RO[:2]
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], axis=1)


def sample_labels(
    rng: np.random.Generator, X_RO: np.ndarray, config: SyntheticConfig
) -> np.ndarray:
    """(n, 3) one preferred base pose per object pose (n, 3): a mode drawn by weight, plus
    Gaussian noise `label_std` in the object frame, expressed in R."""
    n = X_RO.shape[0]
    k = rng.choice(len(config.mode_weights), size=n, p=np.asarray(config.mode_weights))
    X_OB = mode_poses_O(config)[k] + rng.normal(0, 1, size=(n, 3)) * np.asarray(config.label_std)
    return compose_se2(X_RO, X_OB)


@dataclass
class SyntheticDataset:
    """points (n, N, 6), poses (n, 3) labels in R, object_poses (n, 3) X_RO, groups (numpy)."""

    points: np.ndarray
    poses: np.ndarray
    object_poses: np.ndarray
    groups: CloudGroups

    def __len__(self) -> int:
        return self.points.shape[0]


def make_dataset(
    num_scenes: int,
    levels: Sequence[GroupLevel],
    seed: int,
    config: SyntheticConfig = SyntheticConfig(),
) -> SyntheticDataset:
    """`num_scenes` scenes with one mixture-drawn label each; identical for the same seed."""
    rng = np.random.default_rng(seed)
    clouds, objects = zip(*(make_scene(rng, config) for _ in range(num_scenes)), strict=True)
    X_RO = np.stack(objects)
    poses = sample_labels(rng, X_RO, config)
    return SyntheticDataset(
        points=np.stack(clouds),
        poses=poses.astype(np.float32),
        object_poses=X_RO,
        groups=group_batch(clouds, levels),
    )


def iterate_batches(
    dataset: SyntheticDataset,
    batch_size: int,
    seed: int,
    config: SyntheticConfig | None = None,
) -> Iterator[Batch]:
    """Endless shuffled epochs of `Batch`es (torch, CPU); deterministic for a seed.

    With `config`, every batch draws fresh labels for its scenes (as if each scene had
    many successful rollouts); otherwise the dataset's fixed labels are used.
    """
    rng = np.random.default_rng(seed)
    points, poses = torch.from_numpy(dataset.points), torch.from_numpy(dataset.poses)
    groups = dataset.groups.to_torch()
    n = len(dataset)
    while True:
        order = rng.permutation(n)
        for start in range(0, n - batch_size + 1, batch_size):
            idx = torch.from_numpy(order[start : start + batch_size])
            yield Batch(
                points=points[idx],
                groups=groups.index(idx),
                poses=poses[idx]
                if config is None
                else torch.from_numpy(
                    sample_labels(rng, dataset.object_poses[idx.numpy()], config).astype(np.float32)
                ),
            )


def predict_mixtures(
    model: N2MNet, dataset: SyntheticDataset, batch_size: int = 64
) -> tuple[np.ndarray, np.ndarray]:
    """Predicted component means (n, K, 3) and weights (n, K) for every scene (bf16 where
    native)."""
    model.eval()
    means, weights = [], []
    pts = torch.from_numpy(dataset.points)
    groups = dataset.groups.to_torch()
    with torch.inference_mode(), torch.autocast("cpu", torch.bfloat16, enabled=native_bf16()):
        for s in range(0, len(dataset), batch_size):
            sl = slice(s, s + batch_size)
            p = model(pts[sl], groups.index(sl))
            means.append(p.means.float().numpy())
            weights.append(p.weights.float().numpy())
    return np.concatenate(means), np.concatenate(weights)


def mode_errors(
    means: np.ndarray, weights: np.ndarray, true_means: np.ndarray, true_weights: np.ndarray
) -> dict[str, float]:
    """Errors of predicted components (n, K, 3), (n, K) vs true modes (n, K, 3), (K,).

    Per scene, components are matched to modes by the permutation that minimises the
    summed normalised error (position / 5 cm + angle / 5°). Returns the mean, median and
    90th percentile over scenes × modes of the position error (m), θ error (deg, wrapped)
    and weight error, plus the mean predicted weights in decreasing order.
    """
    n, k = true_means.shape[:2]
    if means.shape[1] != k:
        raise ValueError(f"{means.shape[1]} predicted components for {k} true modes")
    perms = [list(p) for p in permutations(range(k))]
    m = np.stack([means[:, p] for p in perms])  # (P, n, K, 3)
    pos = np.linalg.norm(m[..., :2] - true_means[..., :2], axis=-1)
    dth = m[..., 2] - true_means[..., 2]
    ang = np.degrees(np.abs(np.arctan2(np.sin(dth), np.cos(dth))))
    wer = np.abs(np.stack([weights[:, p] for p in perms]) - np.asarray(true_weights))
    choice = (pos / 0.05 + ang / 5.0).sum(-1).argmin(0)  # (n,)
    rows = np.arange(n)
    pos, ang, wer = pos[choice, rows], ang[choice, rows], wer[choice, rows]
    out: dict[str, float] = {}
    for name, v in (("position_error_m", pos), ("theta_error_deg", ang), ("weight_error", wer)):
        out[f"{name}_mean"] = float(v.mean())
        out[f"{name}_median"] = float(np.median(v))
        out[f"{name}_p90"] = float(np.percentile(v, 90))
    out["mean_predicted_weights"] = [float(x) for x in np.sort(weights.mean(0))[::-1]]
    return out


def evaluate_modes(
    model: N2MNet, dataset: SyntheticDataset, config: SyntheticConfig, batch_size: int = 64
) -> dict[str, float]:
    """`mode_errors` of the model's predictions on `dataset` against its true modes."""
    means, weights = predict_mixtures(model, dataset, batch_size)
    truth = true_modes_R(dataset.object_poses, config)
    return mode_errors(means, weights, truth, np.asarray(config.mode_weights))


@dataclass(frozen=True)
class CheckConfig:
    """The `--check` run: model, data and optimisation sizes (≤ 2 min on 2 shared cores).

    `fresh_labels` redraws each scene's label from the mixture whenever it is served:
    with one fixed label per scene a model can memorise which mode each training scene
    drew and predict weights near 0/1 instead of the mixture's.
    """

    model: ModelConfig = ModelConfig(
        encoder=PointBertConfig(
            num_groups=64, group_size=16, dim=64, depth=2, tokenizer_dims=(32, 64, 64)
        ),
        head=GMMHeadConfig(num_components=2, hidden_dims=(128, 128)),
    )
    loss: LossConfig = LossConfig()
    train: TrainConfig = TrainConfig(
        lr=2e-3, warmup_steps=30, max_steps=400, max_time_s=90.0, fixed_covariance_fraction=0.7
    )
    data: SyntheticConfig = SyntheticConfig(num_points=1024)
    num_train: int = 3000
    num_test: int = 300
    batch_size: int = 32
    fresh_labels: bool = True
    seed: int = 0


def train_synthetic(check: CheckConfig) -> tuple[N2MNet, FitResult, dict[str, float]]:
    """Train on the synthetic problem; returns the model, its fit history and held-out errors."""
    model = build_model(check.model, seed=check.seed)
    levels = model.grouping_levels()
    train = make_dataset(check.num_train, levels, seed=check.seed, config=check.data)
    test = make_dataset(check.num_test, levels, seed=check.seed + 1, config=check.data)
    model.head.initialize_from_poses(train.poses, seed=check.seed)
    batches = iterate_batches(
        train, check.batch_size, seed=check.seed, config=check.data if check.fresh_labels else None
    )
    result = fit(model, batches, check.loss, check.train)
    return model, result, evaluate_modes(model, test, check.data)


def passes(metrics: dict[str, float]) -> bool:
    """Both modes recovered: mean errors within 5 cm, 5° and 0.1 weight."""
    return (
        metrics["position_error_m_mean"] <= 0.05
        and metrics["theta_error_deg_mean"] <= 5.0
        and metrics["weight_error_mean"] <= 0.1
    )


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--check", action="store_true", help="train and verify mode recovery")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--time_budget_s", type=float, default=None, help="cap on training wall time"
    )
    parser.add_argument(
        "--num_threads",
        type=int,
        default=1,
        help="torch threads (2 is faster only on an idle machine; on a shared one a "
        "2-thread team was ~10x slower per step)",
    )
    args = parser.parse_args(argv)
    if not args.check:
        parser.print_help()
        return 0
    torch.set_num_threads(args.num_threads)
    base = CheckConfig()
    train = base.train
    if args.time_budget_s is not None:
        train = replace(train, max_time_s=args.time_budget_s)
    check = replace(base, train=train, seed=args.seed)
    t0 = time.perf_counter()
    _, result, metrics = train_synthetic(check)
    last = result.history[-50:]
    report = {
        "passed": passes(metrics),
        **metrics,
        "train_steps": result.steps,
        "scheduled_steps": result.scheduled_steps,
        "train_seconds": round(result.seconds, 1),
        "train_samples_per_s": round(result.steps * check.batch_size / result.seconds, 1),
        "final_nll": float(np.mean([h["nll"] for h in last])),
        "skipped_steps": result.skipped_steps,
        "total_seconds": round(time.perf_counter() - t0, 1),
        "num_threads": args.num_threads,
        "model_config": check.model.to_dict(),
    }
    print(json.dumps(report, indent=2))
    return 0 if report["passed"] else 1


if __name__ == "__main__":
    raise SystemExit(run_main(main))
