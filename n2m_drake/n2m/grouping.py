"""Farthest-point sampling + kNN grouping of point clouds, as index arrays.

Encoders never group points themselves: they receive the index arrays computed here
(numpy, on the CPU, ~1-2 ms per 8192-point cloud), so a data pipeline can compute them
once per cloud and cache them. The indices stay valid under any rigid transform of the
whole cloud (the random Z rotation + translation augmentation), because FPS and kNN only
use distances: the cached indices are exactly the FPS (from the same start point) and kNN
grouping of the transformed cloud, which tests check.

Grouping is hierarchical: level 0 samples centres among the cloud's points and groups
cloud points; level l > 0 samples centres among the level l-1 centres and groups them
(PointNet++ set abstraction). Point-BERT and PointNet use one level.

Measured on the 2-core target (design §10): `fpsample.bucket_fps_kdline_sampling`
8192 -> 64 in ~0.9 ms (exact FPS from `fpsample.fps_sampling` 1.8 ms, 10 ms at 512
centres); `pykdtree` kNN k = 32 in ~0.8 ms.

Start point. `fpsample`'s bucket FPS interprets `start_idx` in its kd-tree's internal
point order, so the actual first centre is some point chosen deterministically from the
geometry, not the point `start_index`; it is returned as `centers[0]`. With
`fps_method="exact"` the first centre is exactly `start_index`, which makes recomputing
the grouping after a rigid transform return the same indices (up to exact distance ties).
Both are exact FPS from their first centre.
"""

from __future__ import annotations

import contextlib
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import fpsample
import numpy as np
import torch
from pykdtree.kdtree import KDTree

from n2m_drake.cpu import torch_threads

FpsMethod = Literal["bucket_kdline", "exact"]


@dataclass(frozen=True)
class GroupLevel:
    """One FPS + kNN level: `num_groups` centres, each with its `group_size` nearest points."""

    num_groups: int
    group_size: int

    def __post_init__(self) -> None:
        if self.num_groups < 1 or self.group_size < 1:
            raise ValueError(f"GroupLevel needs num_groups, group_size >= 1, got {self}")


@dataclass(frozen=True)
class FpsConfig:
    """How centres are sampled.

    Attributes:
        method: "bucket_kdline" (fpsample's QuickFPS, fastest) or "exact" (vanilla FPS
            that starts at `start_index`).
        tree_height: kd-tree height of the bucket method (bucket size 2**h); lowered
            automatically for clouds with fewer than 2**h points.
        start_index: deterministic start (see the module docstring for its meaning).
    """

    method: FpsMethod = "bucket_kdline"
    tree_height: int = 5
    start_index: int = 0


@dataclass(frozen=True)
class CloudGroups:
    """Index arrays of a hierarchical grouping, numpy or torch, optionally batched.

    `centers[l]` has shape (..., G_l) and `neighbors[l]` (..., G_l, k_l); both index the
    points of level l-1 (level 0 indexes the cloud). A leading batch dimension is present
    when the groups come from `group_batch` or `stack_groups`.
    """

    centers: tuple
    neighbors: tuple

    @property
    def num_levels(self) -> int:
        return len(self.centers)

    def index(self, idx: object) -> CloudGroups:
        """The groups of batch entries `idx` (an int slice, index array or tensor)."""
        return CloudGroups(
            centers=tuple(c[idx] for c in self.centers),
            neighbors=tuple(n[idx] for n in self.neighbors),
        )

    def to_torch(self, device: torch.device | str = "cpu") -> CloudGroups:
        """The same indices as int64 torch tensors on `device`."""
        return CloudGroups(
            centers=tuple(
                torch.as_tensor(c, dtype=torch.int64, device=device) for c in self.centers
            ),
            neighbors=tuple(
                torch.as_tensor(n, dtype=torch.int64, device=device) for n in self.neighbors
            ),
        )


def farthest_point_indices(
    xyz: np.ndarray, num_samples: int, fps: FpsConfig = FpsConfig()
) -> np.ndarray:
    """Indices (num_samples,) int64 of an exact farthest-point sample of `xyz` (N, 3).

    Deterministic for a given cloud and `fps`. The indices are unique; when the cloud has
    fewer distinct positions than `num_samples` (FPS would repeat a point) the repeats are
    replaced by the lowest unused indices. Raises ValueError when N < num_samples.
    """
    xyz = _check_xyz(xyz)
    n = xyz.shape[0]
    if n < num_samples:
        raise ValueError(
            f"cannot sample {num_samples} centres from a cloud of {n} points; "
            "pad or resample the cloud to at least that many points first"
        )
    start = int(fps.start_index) % n
    if fps.method == "exact":
        idx = fpsample.fps_sampling(xyz, num_samples, start_idx=start)
    elif fps.method == "bucket_kdline":
        h = max(1, min(fps.tree_height, int(np.log2(n))))
        idx = fpsample.bucket_fps_kdline_sampling(xyz, num_samples, h=h, start_idx=start)
    else:
        raise ValueError(f"unknown FPS method {fps.method!r}; use 'bucket_kdline' or 'exact'")
    return _make_unique(np.asarray(idx, dtype=np.int64), n)


def knn_indices(xyz: np.ndarray, query_xyz: np.ndarray, k: int) -> np.ndarray:
    """Indices (M, k) int64 of the k nearest points of `xyz` (N, 3) to each query (M, 3).

    Rows are ordered by increasing distance. Raises ValueError when k > N.
    """
    xyz = _check_xyz(xyz)
    query_xyz = np.ascontiguousarray(query_xyz, dtype=np.float32)
    if k > xyz.shape[0]:
        raise ValueError(f"kNN with k={k} needs at least {k} points, the cloud has {xyz.shape[0]}")
    with single_threaded_kdtree():
        _, idx = KDTree(xyz).query(query_xyz, k=k)
    return np.asarray(idx, dtype=np.int64).reshape(query_xyz.shape[0], k)


def group_cloud(
    xyz: np.ndarray, levels: Sequence[GroupLevel], fps: FpsConfig = FpsConfig()
) -> CloudGroups:
    """Hierarchical FPS + kNN grouping of one cloud `xyz` (N, 3) (see `CloudGroups`)."""
    points = _check_xyz(xyz)
    centers, neighbors = [], []
    for level in levels:
        c = farthest_point_indices(points, level.num_groups, fps)
        nb = knn_indices(points, points[c], level.group_size)
        centers.append(c)
        neighbors.append(nb)
        points = points[c]
    return CloudGroups(centers=tuple(centers), neighbors=tuple(neighbors))


def stack_groups(groups: Sequence[CloudGroups]) -> CloudGroups:
    """Stack per-cloud numpy groupings (same levels) into one batched numpy grouping."""
    if not groups:
        raise ValueError("stack_groups needs at least one grouping")
    num_levels = groups[0].num_levels
    if any(g.num_levels != num_levels for g in groups):
        raise ValueError("all groupings must have the same number of levels")
    return CloudGroups(
        centers=tuple(np.stack([g.centers[i] for g in groups]) for i in range(num_levels)),
        neighbors=tuple(np.stack([g.neighbors[i] for g in groups]) for i in range(num_levels)),
    )


def group_batch(
    clouds: Sequence[np.ndarray], levels: Sequence[GroupLevel], fps: FpsConfig = FpsConfig()
) -> CloudGroups:
    """Group each cloud (N_i, >=3; only xyz columns are used) and stack the results.

    The clouds may have different sizes; the stacked indices then index each cloud's own
    points, so a batch tensor built from them must keep each cloud's point order.
    """
    return stack_groups([group_cloud(np.asarray(c)[:, :3], levels, fps) for c in clouds])


def single_threaded_kdtree() -> contextlib.AbstractContextManager[None]:
    """Run pykdtree queries on one OpenMP thread, restoring the thread count afterwards.

    A query of ~64 centres gains nothing from threads, and on a shared or oversubscribed
    machine (parallel trial workers, other jobs) a 2-thread team waiting for a descheduled
    thread made it ~10x slower (12 ms instead of 1 ms, measured here). Once torch is
    imported, pykdtree's OpenMP calls resolve to torch's libgomp (loaded globally), so
    torch's thread setting is the one that governs them.
    """
    return torch_threads(1)


def _check_xyz(xyz: np.ndarray) -> np.ndarray:
    xyz = np.asarray(xyz)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise ValueError(f"expected an (N, 3) xyz array, got shape {xyz.shape}")
    if not np.all(np.isfinite(xyz)):
        raise ValueError("the cloud contains non-finite coordinates; filter them out first")
    return np.ascontiguousarray(xyz, dtype=np.float32)


def _make_unique(idx: np.ndarray, n: int) -> np.ndarray:
    _, first = np.unique(idx, return_index=True)
    if first.size == idx.size:
        return idx
    repeated = np.ones(idx.size, dtype=bool)
    repeated[first] = False
    unused = np.setdiff1d(np.arange(n, dtype=np.int64), idx, assume_unique=False)
    out = idx.copy()
    out[repeated] = unused[: int(repeated.sum())]
    return out
