"""Cloud filters: voxel downsampling, statistical outlier removal, axis-aligned crop.

All filters are deterministic and return a new `PointCloudXYZRGB` (colours preserved).

`voxel_downsample` is a numpy sort-and-reduce rather than Open3D's `voxel_down_sample`: Open3D
anchors its voxels at the cloud's own min bound and emits them in hash-map order (which differs
between platforms, isl-org/Open3D#1906); ours uses a world-anchored lattice (voxel k covers
[k·s, (k+1)·s)), so two captures of the same surface fall into the same voxels, and emits voxels
in sorted key order. Output equals Open3D's when their lattices coincide (tested).
`remove_statistical_outliers` uses Open3D's kNN implementation. `grid_inlier_mask` is a
radius-style outlier rule on a lattice (no tree, ~1 ms for 8192 points): N2M inference uses it.
"""

from __future__ import annotations

import itertools

import numpy as np
import open3d as o3d

from n2m_drake.perception.cloud import PointCloudXYZRGB

_KEY_BITS = 21  # per axis: keys cover ±2**20 voxels (±10 km at 1 cm) around the world origin.
_KEY_OFFSET = 1 << (_KEY_BITS - 1)


def voxel_keys(xyz: np.ndarray, voxel_size_m: float) -> np.ndarray:
    """int64 key of the world-anchored voxel that holds each point (same key ⇔ same voxel).

    Keys order voxels lexicographically by (i, j, k) and adding
    `voxel_key_offset(di, dj, dk)` to a key gives its neighbour's key."""
    idx = np.floor(np.asarray(xyz, dtype=np.float64) / voxel_size_m).astype(np.int64)
    idx += _KEY_OFFSET
    # One flat min/max (a per-axis reduction over an (N, 3) array is ~10x slower); the margin
    # of 1 keeps neighbour keys (±1 per axis) inside the packing.
    if idx.size and (idx.min() < 1 or idx.max() >= (1 << _KEY_BITS) - 1):
        raise ValueError(
            f"cloud reaches beyond {_KEY_OFFSET - 1} voxels of {voxel_size_m} m from the origin"
        )
    return (idx[:, 0] << (2 * _KEY_BITS)) | (idx[:, 1] << _KEY_BITS) | idx[:, 2]


def voxel_key_offset(di: int, dj: int, dk: int) -> int:
    """What to add to a `voxel_keys` key for the voxel (di, dj, dk) away (|d| <= 1 per axis)."""
    return (di << (2 * _KEY_BITS)) + (dj << _KEY_BITS) + dk


def voxel_downsample(cloud: PointCloudXYZRGB, voxel_size_m: float) -> PointCloudXYZRGB:
    """One point per occupied voxel of side `voxel_size_m`: the mean position and the mean
    colour (rounded) of the points in it. Voxels are world-anchored and emitted in key order,
    so the result does not depend on the input's point order (up to float rounding)."""
    if len(cloud) == 0:
        _check_voxel_size(voxel_size_m)
        return PointCloudXYZRGB.empty()
    return VoxelGrid(cloud, voxel_size_m).means()


def _check_voxel_size(voxel_size_m: float) -> None:
    if not voxel_size_m > 0:
        raise ValueError(f"voxel_size_m must be > 0, got {voxel_size_m}")


class VoxelGrid:
    """The occupied voxels of a (non-empty) cloud, numbered 0 … `num_voxels` − 1 in key order
    (the order `voxel_downsample` emits them), and their mean points on demand.

    The points are sorted by voxel key once (`order`; voxel v holds the points
    ``order[starts[v]:starts[v] + counts[v]]``). `means(voxels)` averages only the voxels asked
    for when they are few against the points (N2M inference draws 8192 of the ~40k voxels of
    an uncropped head-camera view: its 15 ms budget), and otherwise every voxel once, then
    looks the asked ones up (a cropped view of 1–8k points).
    """

    def __init__(self, cloud: PointCloudXYZRGB, voxel_size_m: float) -> None:
        _check_voxel_size(voxel_size_m)
        if len(cloud) == 0:
            raise ValueError("VoxelGrid: the cloud is empty")
        self.cloud = cloud
        keys = voxel_keys(cloud.xyz, voxel_size_m)
        self.order = np.argsort(keys)
        sorted_keys = keys[self.order]
        first = np.empty(len(keys), dtype=bool)
        first[0] = True
        np.not_equal(sorted_keys[1:], sorted_keys[:-1], out=first[1:])
        self.starts = np.flatnonzero(first)
        self.counts = np.diff(np.append(self.starts, len(keys)))
        self.keys = sorted_keys[self.starts]  # each voxel's `voxel_keys` key (world-anchored)
        self._first = first
        self._every_mean: PointCloudXYZRGB | None = None

    @property
    def num_voxels(self) -> int:
        return len(self.counts)

    def means(self, voxels: np.ndarray | None = None) -> PointCloudXYZRGB:
        """The mean point (position, rounded colour) of each voxel in `voxels` (indices, in that
        order, repeats allowed; None: every voxel)."""
        if voxels is None:
            return self._all_means()
        voxels = np.asarray(voxels, dtype=np.int64).reshape(-1)
        if len(voxels) == 0:
            return PointCloudXYZRGB.empty()
        if len(self.order) <= 2 * len(voxels):
            # Few points per asked voxel (a cropped head-camera view: 1-8k points, 8192 draws):
            # every voxel's mean once, then a lookup, ~3x cheaper than gathering the asked
            # voxels' runs. The same values in practice: the float64 sums of a voxel's float32
            # coordinates (similar magnitudes, a few dozen points) are exact in any order (not
            # guaranteed when a voxel mixes ~1e-12 with ~1e-2 values), so both ways give
            # bit-identical means (checked on the bench's views and every shipped checkpoint's
            # poses).
            if self._every_mean is None:
                self._every_mean = self._all_means()
            return self._every_mean.select(voxels)
        # The sorted positions of the asked voxels' points, one run per voxel, concatenated.
        counts = self.counts[voxels]
        run_starts = np.cumsum(counts) - counts
        positions = np.repeat(self.starts[voxels] - run_starts, counts)
        positions += np.arange(len(positions))
        points = self.order[positions]
        gathered = self.cloud.select(points)
        xyz = np.add.reduceat(gathered.xyz.astype(np.float64), run_starts, axis=0)
        rgb = np.add.reduceat(gathered.rgb.astype(np.int64), run_starts, axis=0)
        return _mean_cloud(xyz, rgb, counts)

    def _all_means(self) -> PointCloudXYZRGB:
        # Every voxel: sums by bincount over each point's voxel number (~1.5x faster than
        # reduceat over the sorted, gathered float64 copies).
        voxel = np.empty(len(self.order), dtype=np.int64)
        voxel[self.order] = np.cumsum(self._first) - 1
        n = self.num_voxels
        xyz = np.empty((n, 3))
        rgb = np.empty((n, 3))
        for j in range(3):
            xyz[:, j] = np.bincount(voxel, weights=self.cloud.xyz[:, j], minlength=n)
            rgb[:, j] = np.bincount(voxel, weights=self.cloud.rgb[:, j], minlength=n)
        return _mean_cloud(xyz, rgb, self.counts)


def _mean_cloud(xyz_sums: np.ndarray, rgb_sums: np.ndarray, counts: np.ndarray):
    counts = counts[:, None]
    return PointCloudXYZRGB(
        (xyz_sums / counts).astype(np.float32),
        np.clip(np.rint(rgb_sums / counts), 0, 255).astype(np.uint8),
    )


_NEIGHBOUR_BLOCK = tuple(itertools.product((-1, 0, 1), repeat=3))


def grid_inlier_mask(
    xyz: np.ndarray, cell_m: float, min_neighbors: int, max_dense_cells: int = 4_000_000
) -> np.ndarray:
    """(N,) bool: True for points with at least `min_neighbors` *other* points in the 3×3×3
    block of world-anchored cells (side `cell_m`) around their own cell.

    A radius outlier rule on a lattice: every other point within `cell_m` along each axis is
    counted, none farther than 2·`cell_m` along some axis. The counts are box sums over a
    dense count grid of the points' bounding box (cumulative neighbour sums along each axis);
    when that box would exceed `max_dense_cells`, over sorted cell keys instead (same answer,
    a few times slower).
    """
    if not cell_m > 0:
        raise ValueError(f"cell_m must be > 0, got {cell_m}")
    if min_neighbors < 1:
        raise ValueError(f"min_neighbors must be >= 1, got {min_neighbors}")
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    if len(xyz) == 0:
        return np.zeros(0, dtype=bool)
    idx = np.floor(xyz / cell_m).astype(np.int64)
    # A one-cell border so that every neighbour of an occupied cell is inside the box.
    idx -= idx.min(axis=0) - 1
    shape = idx.max(axis=0) + 2
    if int(np.prod(shape)) <= max_dense_cells:
        flat = (idx[:, 0] * shape[1] + idx[:, 1]) * shape[2] + idx[:, 2]
        counts = np.bincount(flat, minlength=int(np.prod(shape))).astype(np.int32)
        block = counts.reshape(tuple(shape))
        for axis in range(3):
            summed = block.copy()
            lower = [slice(None)] * 3
            upper = [slice(None)] * 3
            lower[axis], upper[axis] = slice(1, None), slice(None, -1)
            summed[tuple(lower)] += block[tuple(upper)]
            summed[tuple(upper)] += block[tuple(lower)]
            block = summed
        neighbours = block.reshape(-1)[flat] - 1
    else:
        keys = voxel_keys(xyz, cell_m)
        cells, inverse, counts = np.unique(keys, return_inverse=True, return_counts=True)
        offsets = np.array([voxel_key_offset(*d) for d in _NEIGHBOUR_BLOCK], dtype=np.int64)
        wanted = (cells[:, None] + offsets).reshape(-1)
        at = np.minimum(np.searchsorted(cells, wanted), len(cells) - 1)
        found = np.where(cells[at] == wanted, counts[at], 0)
        neighbours = found.reshape(len(cells), len(offsets)).sum(axis=1)[inverse] - 1
    return neighbours >= min_neighbors


def statistical_inlier_index(
    cloud: PointCloudXYZRGB, nb_neighbors: int = 20, std_ratio: float = 2.0
) -> np.ndarray:
    """Sorted indices of the points kept by Open3D's `remove_statistical_outlier`: a point is an
    outlier when its mean distance to its `nb_neighbors` nearest neighbours exceeds the cloud's
    mean of that statistic by more than `std_ratio` standard deviations."""
    if nb_neighbors < 1:
        raise ValueError(f"nb_neighbors must be >= 1, got {nb_neighbors}")
    if not std_ratio > 0:
        raise ValueError(f"std_ratio must be > 0, got {std_ratio}")
    if len(cloud) <= nb_neighbors:
        # Too few points for the statistic to mean anything: keep them all.
        return np.arange(len(cloud), dtype=np.int64)
    pcd = o3d.geometry.PointCloud()
    pcd.points = o3d.utility.Vector3dVector(cloud.xyz.astype(np.float64))
    _, index = pcd.remove_statistical_outlier(nb_neighbors=nb_neighbors, std_ratio=std_ratio)
    return np.sort(np.asarray(index, dtype=np.int64))


def remove_statistical_outliers(
    cloud: PointCloudXYZRGB, nb_neighbors: int = 20, std_ratio: float = 2.0
) -> PointCloudXYZRGB:
    """The cloud without statistical outliers (see `statistical_inlier_index`), in input order.
    Clouds with at most `nb_neighbors` points are returned unchanged (as a copy)."""
    return cloud.select(statistical_inlier_index(cloud, nb_neighbors, std_ratio))


def crop_box(
    cloud: PointCloudXYZRGB,
    lower: np.ndarray | tuple[float, float, float],
    upper: np.ndarray | tuple[float, float, float],
) -> PointCloudXYZRGB:
    """Points with lower <= xyz <= upper on every axis (inclusive, in the cloud's frame), in
    input order. Use ±inf to leave an axis unbounded."""
    lower = np.asarray(lower, dtype=np.float64).reshape(3)
    upper = np.asarray(upper, dtype=np.float64).reshape(3)
    if np.any(lower > upper):
        raise ValueError(f"crop_box: lower {lower} exceeds upper {upper}")
    xyz = cloud.xyz.astype(np.float64)
    keep = np.all((xyz >= lower) & (xyz <= upper), axis=1)
    return cloud.select(keep)


def workspace_mask(
    xyz_W: np.ndarray, p_W: np.ndarray, radius_m: float | None, min_height_m: float | None
) -> np.ndarray:
    """(N,) bool: the points within `radius_m` of `p_W` in the horizontal plane and at least
    `min_height_m` above the floor (world z); None leaves that bound off. N2M's input crop:
    a head-camera view is ~50 % floor and ~20 % far walls, and the few voxels of a small
    target would otherwise be a ~0.1 % share of the drawn points."""
    xyz = np.asarray(xyz_W).reshape(-1, 3)
    keep = np.ones(len(xyz), dtype=bool)
    if min_height_m is not None:
        keep &= xyz[:, 2] >= min_height_m
    if radius_m is not None:
        dx, dy = xyz[:, 0] - p_W[0], xyz[:, 1] - p_W[1]
        keep &= dx * dx + dy * dy <= radius_m * radius_m
    return keep
