"""A 2D occupancy grid projected from a world-frame cloud, and a fast footprint checker.

Design §5/§7: a 2 cm grid of the points between 5 cm and 2 m above the floor; base poses are
checked against it with a per-yaw lookup (72 bins) so one check is ~µs. Cells form a
world-anchored lattice: cell (i, j) covers [i·r, (i+1)·r) × [j·r, (j+1)·r) in world x, y
(r = resolution), stored relative to `origin_cell`. Outside the grid is *unknown*, counted as
free unless `unknown_is_occupied`.

A pose is (x, y, θ) of the base frame B in world: p_WB = (x, y), yaw θ about +z.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from n2m_drake.perception.cloud import PointCloudXYZRGB


def _raw_xyz(cloud_or_xyz: PointCloudXYZRGB | np.ndarray) -> np.ndarray:
    xyz = cloud_or_xyz.xyz if isinstance(cloud_or_xyz, PointCloudXYZRGB) else cloud_or_xyz
    return np.asarray(xyz).reshape(-1, 3)


def _xyz_of(cloud_or_xyz: PointCloudXYZRGB | np.ndarray) -> np.ndarray:
    xyz = np.asarray(_raw_xyz(cloud_or_xyz), dtype=np.float64)
    return xyz[np.isfinite(xyz).all(axis=1)]


@dataclass(eq=False)
class OccupancyGrid:
    """`occupied[i, j]` is True when some obstacle point fell into cell
    (origin_cell[0] + i, origin_cell[1] + j) of the world lattice of side `resolution_m`."""

    occupied: np.ndarray
    origin_cell: np.ndarray
    resolution_m: float
    unknown_is_occupied: bool = False

    def __post_init__(self) -> None:
        self.occupied = np.ascontiguousarray(self.occupied, dtype=bool)
        self.origin_cell = np.asarray(self.origin_cell, dtype=np.int64).reshape(2)
        if self.occupied.ndim != 2 or min(self.occupied.shape) < 1:
            raise ValueError(
                f"OccupancyGrid: occupied must be a non-empty 2D array, got {self.occupied.shape}"
            )
        if not self.resolution_m > 0:
            raise ValueError(f"OccupancyGrid: resolution_m must be > 0, got {self.resolution_m}")

    @classmethod
    def from_cloud(
        cls,
        cloud_or_xyz: PointCloudXYZRGB | np.ndarray,
        resolution_m: float = 0.02,
        min_height_m: float = 0.05,
        max_height_m: float = 2.0,
        bounds: Any = None,
        padding_m: float = 0.1,
        unknown_is_occupied: bool = False,
    ) -> OccupancyGrid:
        """Projects the points with min_height_m <= z <= max_height_m onto the xy grid.

        `bounds` = ((x_min, y_min), (x_max, y_max)) in metres fixes the mapped area (points
        outside it are ignored); by default it is the xy extent of *all* finite points (floor
        included: seen floor is known free space), grown by `padding_m` on every side.
        """
        if not resolution_m > 0:
            raise ValueError(f"resolution_m must be > 0, got {resolution_m}")
        if not min_height_m <= max_height_m:
            raise ValueError(f"min_height_m {min_height_m} > max_height_m {max_height_m}")
        if bounds is None:
            xyz = _xyz_of(cloud_or_xyz)
            lo = xyz[:, :2].min(axis=0) if len(xyz) else np.zeros(2)
            hi = xyz[:, :2].max(axis=0) if len(xyz) else np.zeros(2)
            lo, hi = lo - padding_m, hi + padding_m
        else:
            lo, hi = (np.asarray(b, dtype=np.float64).reshape(2) for b in bounds)
            if np.any(lo > hi):
                raise ValueError(f"bounds: lower {lo} exceeds upper {hi}")
            # Only points in the height band and within a cell of the bounds can mark a cell:
            # select them in the input's dtype before the float64 copy (N2M inference maps a
            # small area around its candidates out of a ~50k-point view). NaNs fail the tests.
            raw = _raw_xyz(cloud_or_xyz)
            x, y, z = raw[:, 0], raw[:, 1], raw[:, 2]
            (x0, y0), (x1, y1) = lo - resolution_m, hi + resolution_m
            near = (x >= x0) & (x <= x1) & (y >= y0) & (y <= y1)
            near &= (z >= min_height_m) & (z <= max_height_m)
            xyz = _xyz_of(raw.take(np.flatnonzero(near), axis=0))  # ~10x cheaper than raw[near]
        origin_cell = np.floor(lo / resolution_m).astype(np.int64)
        shape = np.floor(hi / resolution_m).astype(np.int64) - origin_cell + 1
        occupied = np.zeros(tuple(shape), dtype=bool)
        band = xyz[(xyz[:, 2] >= min_height_m) & (xyz[:, 2] <= max_height_m)]
        ij = np.floor(band[:, :2] / resolution_m).astype(np.int64) - origin_cell
        inside = np.all((ij >= 0) & (ij < shape), axis=1)
        occupied[ij[inside, 0], ij[inside, 1]] = True
        return cls(occupied, origin_cell, float(resolution_m), unknown_is_occupied)

    @property
    def shape(self) -> tuple[int, int]:
        return self.occupied.shape

    @property
    def origin_xy_m(self) -> np.ndarray:
        """World xy of the lower corner of cell (0, 0)."""
        return self.origin_cell * self.resolution_m

    @property
    def extent_xy_m(self) -> tuple[np.ndarray, np.ndarray]:
        """(lower, upper) world xy corners of the mapped area."""
        lo = self.origin_xy_m
        return lo, lo + np.asarray(self.shape) * self.resolution_m

    def cell_index(self, xy_W: np.ndarray) -> np.ndarray:
        """(N, 2) int64 grid indices (i, j) of world points; may lie outside the grid."""
        xy = np.asarray(xy_W, dtype=np.float64).reshape(-1, 2)
        return np.floor(xy / self.resolution_m).astype(np.int64) - self.origin_cell

    def is_occupied_xy(self, xy_W: np.ndarray) -> np.ndarray:
        """(N,) bool: the cell holding each world point is occupied (outside the grid:
        `unknown_is_occupied`)."""
        ij = self.cell_index(xy_W)
        inside = np.all((ij >= 0) & (ij < np.asarray(self.shape)), axis=1)
        result = np.full(len(ij), self.unknown_is_occupied, dtype=bool)
        result[inside] = self.occupied[ij[inside, 0], ij[inside, 1]]
        return result

    def occupied_cell_centers_xy(self) -> np.ndarray:
        """(M, 2) world xy of the occupied cells' centres."""
        ij = np.argwhere(self.occupied)
        return (ij + self.origin_cell + 0.5) * self.resolution_m


@dataclass(frozen=True)
class Footprint:
    """The base's rectangle in its own frame B (design §2: the Omron-like base), grown by
    `inflation_m` on every side as a safety margin."""

    x_min_m: float = -0.52
    x_max_m: float = 0.11
    y_min_m: float = -0.25
    y_max_m: float = 0.25
    inflation_m: float = 0.0

    def __post_init__(self) -> None:
        if not (self.x_min_m < self.x_max_m and self.y_min_m < self.y_max_m):
            raise ValueError(f"Footprint: empty rectangle {self}")
        if self.inflation_m < 0:
            raise ValueError(f"Footprint: inflation_m must be >= 0, got {self.inflation_m}")

    def bounds_B(self, inflated: bool = True) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) in B, with the inflation if `inflated`."""
        m = self.inflation_m if inflated else 0.0
        return (self.x_min_m - m, self.x_max_m + m, self.y_min_m - m, self.y_max_m + m)

    def corners_B(self, inflated: bool = True) -> np.ndarray:
        """(4, 2) corners in B, counter-clockwise."""
        x0, x1, y0, y1 = self.bounds_B(inflated)
        return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=np.float64)

    def max_radius_m(self, inflated: bool = True) -> float:
        """Largest distance from B's origin (the turning axis) to the rectangle."""
        return float(np.linalg.norm(self.corners_B(inflated), axis=1).max())

    def corners_W(self, pose: np.ndarray, inflated: bool = True) -> np.ndarray:
        """World corners for a pose (3,) → (4, 2), or poses (N, 3) → (N, 4, 2)."""
        poses = np.asarray(pose, dtype=np.float64)
        p = poses.reshape(-1, 3)
        c, s = np.cos(p[:, 2]), np.sin(p[:, 2])
        q = self.corners_B(inflated)
        x = p[:, None, 0] + c[:, None] * q[:, 0] - s[:, None] * q[:, 1]
        y = p[:, None, 1] + s[:, None] * q[:, 0] + c[:, None] * q[:, 1]
        out = np.stack([x, y], axis=-1)
        return out[0] if poses.ndim == 1 else out

    def signed_distance_W(
        self, pose: np.ndarray, xy_W: np.ndarray, inflated: bool = True
    ) -> np.ndarray:
        """(M,) signed distance (m) from the rectangle at `pose` (3,) to world points: > 0
        outside, <= 0 inside."""
        x, y, theta = (float(v) for v in pose)
        d = np.asarray(xy_W, dtype=np.float64).reshape(-1, 2) - (x, y)
        c, s = math.cos(theta), math.sin(theta)
        qx, qy = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
        x0, x1, y0, y1 = self.bounds_B(inflated)
        ox = np.maximum(np.maximum(x0 - qx, qx - x1), 0.0)
        oy = np.maximum(np.maximum(y0 - qy, qy - y1), 0.0)
        inside_depth = np.minimum(np.minimum(qx - x0, x1 - qx), np.minimum(qy - y0, y1 - qy))
        return np.where((ox > 0) | (oy > 0), np.hypot(ox, oy), -inside_depth)


@functools.lru_cache(maxsize=32)
def footprint_spans(
    footprint: Footprint, resolution_m: float, num_yaw_bins: int, yaw_margin_m: float
) -> tuple[np.ndarray, ...]:
    """Per yaw bin, (rows, 3) int64 [di, dj_lo, dj_hi]: the cells (i0 + di, j0 + dj) that the
    inflated rectangle can touch for p_WB anywhere in cell (i0, j0) and θ anywhere in the bin
    (bin b covers [(b − ½)·Δθ, (b + ½)·Δθ]). Depends only on the geometry, so it is cached and
    shared by every grid with the same resolution."""
    r = resolution_m
    bin_width_rad = 2.0 * math.pi / num_yaw_bins
    x0, x1, y0, y1 = footprint.bounds_B(inflated=True)
    radius = footprint.max_radius_m(inflated=True)
    # Sub-yaws spaced so that rotating by half their spacing moves no rectangle point by more
    # than yaw_margin_m (arc ≥ chord).
    num_sub = max(1, math.ceil(radius * bin_width_rad / (2.0 * yaw_margin_m)))
    step = bin_width_rad / num_sub
    margin = radius * step / 2.0 + 1e-9
    hx, hy = (x1 - x0) / 2.0 + margin, (y1 - y0) / 2.0 + margin
    cbx, cby = (x0 + x1) / 2.0, (y0 + y1) / 2.0
    reach = math.ceil((radius + margin) / r) + 2
    d = np.arange(-reach, reach + 1) * r
    dx, dy = np.meshgrid(d, d, indexing="ij")
    spans = []
    for b in range(num_yaw_bins):
        touched = np.zeros(dx.shape, dtype=bool)
        for k in range(num_sub):
            theta = (b - 0.5) * bin_width_rad + (k + 0.5) * step
            c, s = math.cos(theta), math.sin(theta)
            ac, as_ = abs(c), abs(s)
            ex, ey = dx - (c * cbx - s * cby), dy - (s * cbx + c * cby)
            # Separating-axis test: the square of half-side r centred at the offset (all
            # positions of that cell relative to any p_WB in the base cell) vs the rectangle.
            touched |= (
                (np.abs(ex) <= r + hx * ac + hy * as_)
                & (np.abs(ey) <= r + hx * as_ + hy * ac)
                & (np.abs(c * ex + s * ey) <= hx + r * (ac + as_))
                & (np.abs(-s * ex + c * ey) <= hy + r * (ac + as_))
            )
        rows = np.flatnonzero(touched.any(axis=1))
        # One run per row from the first to the last touched cell (a superset if a row of the
        # union were ever split).
        first = touched[rows].argmax(axis=1)
        last = touched.shape[1] - 1 - touched[rows, ::-1].argmax(axis=1)
        span = np.stack([rows - reach, first - reach, last - reach], axis=1).astype(np.int64)
        span.setflags(write=False)
        spans.append(span)
    return tuple(spans)


@functools.lru_cache(maxsize=64)
def _span_offsets(
    footprint: Footprint,
    resolution_m: float,
    num_yaw_bins: int,
    yaw_margin_m: float,
    row_stride: int,
) -> tuple[np.ndarray, np.ndarray]:
    """(num_bins, max_rows) flat prefix-sum offsets [lo, hi) of `footprint_spans` runs in a
    padded grid whose rows are `row_stride` apart; cached because N2M inference builds a small
    grid per call around its candidates, and grids of the same width (the same spread of
    candidates, e.g. one mode mean) reuse them. Empty padding runs have lo == hi, so they add
    0. Read-only."""
    spans = footprint_spans(footprint, resolution_m, num_yaw_bins, yaw_margin_m)
    num_rows = max(len(s) for s in spans)
    off_lo = np.zeros((len(spans), num_rows), dtype=np.int64)
    off_hi = np.zeros((len(spans), num_rows), dtype=np.int64)
    for b, s in enumerate(spans):
        di, lo, hi = s[:, 0], s[:, 1], s[:, 2]
        off_lo[b, : len(s)] = di * row_stride + lo
        off_hi[b, : len(s)] = di * row_stride + hi + 1
    off_lo.setflags(write=False)
    off_hi.setflags(write=False)
    return off_lo, off_hi


@functools.lru_cache(maxsize=32)
def _span_stats(
    footprint: Footprint, resolution_m: float, num_yaw_bins: int, yaw_margin_m: float
) -> tuple[int, tuple[int, ...]]:
    """(largest |cell offset| of any run, cells per bin) of `footprint_spans`; cached for the
    same reason (N2M inference builds a checker per call)."""
    spans = footprint_spans(footprint, resolution_m, num_yaw_bins, yaw_margin_m)
    max_offset = max(int(np.abs(s).max()) for s in spans)
    return max_offset, tuple(int((s[:, 2] - s[:, 1] + 1).sum()) for s in spans)


class FootprintChecker:
    """Footprint-vs-grid collision checks through a per-yaw-bin lookup.

    For each of `num_yaw_bins` yaw bins it precomputes which cells, relative to the cell that
    holds p_WB, the (inflated) rectangle can touch for *any* position inside that cell and any
    yaw inside the bin (yaw sampled finely within the bin, the rectangle grown by the chord
    that sampling can miss). Those cells are stored as one contiguous run per grid row, and a
    check sums the grid's row-wise prefix sums over the runs: no loop over cells.

    Promise (conservative): a pose is reported free only if no occupied cell, taken as its
    whole square (so also any obstacle point inside it), intersects the inflated rectangle.
    Over-conservatism is bounded (`conservatism_bound_m`): a pose is reported colliding only if
    some occupied cell centre lies within 1.5·√2·r + √2·(inflation_m + yaw_margin_m) + ρ·Δθ
    of the uninflated rectangle (ρ: its largest radius, Δθ: the bin width) — with the defaults
    (2 cm cells, 72 bins) about 10 cm, half of it from the bin width; more bins shrink it.
    """

    def __init__(
        self,
        grid: OccupancyGrid,
        footprint: Footprint | None = None,
        num_yaw_bins: int = 72,
        yaw_margin_m: float | None = None,
    ) -> None:
        """`yaw_margin_m` bounds the growth that covers yaws between the sampled ones inside a
        bin (default: a quarter cell); smaller is tighter and only costs precomputation."""
        if num_yaw_bins < 1:
            raise ValueError(f"num_yaw_bins must be >= 1, got {num_yaw_bins}")
        self.grid = grid
        self.footprint = footprint if footprint is not None else Footprint()
        self.num_yaw_bins = int(num_yaw_bins)
        self.yaw_margin_m = 0.25 * grid.resolution_m if yaw_margin_m is None else yaw_margin_m
        if not self.yaw_margin_m > 0:
            raise ValueError(f"yaw_margin_m must be > 0, got {yaw_margin_m}")
        self._centres: np.ndarray | None = None
        self._bin_width_rad = 2.0 * math.pi / self.num_yaw_bins
        self.max_offset_cells, offsets_per_bin = _span_stats(
            self.footprint, float(grid.resolution_m), self.num_yaw_bins, float(self.yaw_margin_m)
        )
        # Pad the grid by 2 × the reach, filled with the unknown value: a pose whose cell is
        # within `reach` of the grid then sees only padded cells; one farther away sees only
        # unknown cells, which needs no lookup.
        self._reach = self.max_offset_cells
        pad = 2 * self._reach + 1
        self._pad = pad
        padded = np.pad(self.grid.occupied, pad, constant_values=self.grid.unknown_is_occupied)
        self._row_stride = padded.shape[1] + 1
        prefix = np.zeros((padded.shape[0], padded.shape[1] + 1), dtype=np.int32)
        np.cumsum(padded, axis=1, out=prefix[:, 1:])
        self._prefix_flat = prefix.reshape(-1)
        self._off_lo, self._off_hi = _span_offsets(
            self.footprint,
            float(grid.resolution_m),
            self.num_yaw_bins,
            float(self.yaw_margin_m),
            self._row_stride,
        )
        # Per-bin row views: indexing a list is cheaper than slicing a 2D array per call.
        self._off_lo_rows = list(self._off_lo)
        self._off_hi_rows = list(self._off_hi)
        self._offsets_per_bin = offsets_per_bin

    @property
    def conservatism_bound_m(self) -> float:
        """Distance within which an occupied cell centre must lie of the uninflated rectangle
        for a pose to be reported colliding (see the class docstring)."""
        r = self.grid.resolution_m
        rho = self.footprint.max_radius_m(inflated=False)
        grow = self.footprint.inflation_m + self.yaw_margin_m
        return 1.5 * math.sqrt(2.0) * r + math.sqrt(2.0) * grow + rho * self._bin_width_rad

    def _lookup(self, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per pose: yaw bin, flat base index into the padded prefix, and whether it is near."""
        r = self.grid.resolution_m
        ij = np.floor(poses[:, :2] / r).astype(np.int64) - self.grid.origin_cell
        near = np.all((ij >= -self._reach) & (ij < np.asarray(self.grid.shape) + self._reach), 1)
        ij = np.where(near[:, None], ij, 0) + self._pad
        base = ij[:, 0] * self._row_stride + ij[:, 1]
        b = np.rint(poses[:, 2] / self._bin_width_rad).astype(np.int64) % self.num_yaw_bins
        return b, base, near

    def are_free(self, poses: np.ndarray) -> np.ndarray:
        """(N,) bool for poses (N, 3) = (x, y, θ); see the class promise."""
        poses = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
        b, base, near = self._lookup(poses)
        P = self._prefix_flat
        hit = P[base[:, None] + self._off_hi[b]] != P[base[:, None] + self._off_lo[b]]
        free = ~hit.any(axis=1)
        far_free = not self.grid.unknown_is_occupied
        return np.where(near, free, far_free)

    def is_free(self, x: float, y: float, theta: float) -> bool:
        """Same answer as `are_free` for one pose, with less overhead."""
        r = self.grid.resolution_m
        i = math.floor(x / r) - int(self.grid.origin_cell[0])
        j = math.floor(y / r) - int(self.grid.origin_cell[1])
        nx, ny = self.grid.shape
        if not (-self._reach <= i < nx + self._reach and -self._reach <= j < ny + self._reach):
            return not self.grid.unknown_is_occupied
        base = (i + self._pad) * self._row_stride + j + self._pad
        b = int(round(theta / self._bin_width_rad)) % self.num_yaw_bins
        P = self._prefix_flat
        return not (
            P.take(self._off_hi_rows[b] + base) != P.take(self._off_lo_rows[b] + base)
        ).any()

    def clearance_m(self, x: float, y: float, theta: float, max_distance_m: float = 1.0) -> float:
        """Signed distance (m) from the *uninflated* rectangle to the nearest occupied cell
        centre, capped at `max_distance_m`; negative when a centre lies inside. Exact over cell
        centres (not conservative like `is_free`); unknown cells are ignored."""
        centres = self._occupied_centres()
        if len(centres) == 0:
            return float(max_distance_m)
        reach = self.footprint.max_radius_m(inflated=False) + max_distance_m
        d2 = (centres[:, 0] - x) ** 2 + (centres[:, 1] - y) ** 2
        near = centres[d2 <= reach**2]
        if len(near) == 0:
            return float(max_distance_m)
        sd = self.footprint.signed_distance_W((x, y, theta), near, inflated=False)
        return float(min(sd.min(), max_distance_m))

    def _occupied_centres(self) -> np.ndarray:
        if self._centres is None:
            self._centres = self.grid.occupied_cell_centers_xy()
        return self._centres

    @property
    def num_offsets_per_bin(self) -> list[int]:
        """Cells in each bin's lookup (for diagnostics)."""
        return list(self._offsets_per_bin)
