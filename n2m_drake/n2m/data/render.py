"""Rendering a scene cloud S from new head-camera poses: a vectorized z-buffer (design §5, §10).

For each view, every point of S that can reach the image is transformed into the camera frame
C, projected with Drake's pixel convention (pixel u covers [u, u + 1): `floor`, the inverse of
the i + 0.5 back-projection in `depth_to_points_C`), and kept only if its z-depth lies in the
sensor's valid range (the real sensor reports inf beyond it and 0 below; both are dropped) and
its pixel is not covered by the robot's own body (the head camera is base-fixed and the arm
starts at home, so the robot's silhouette is one fixed pixel mask). One `np.minimum.at` over a
packed int64 key (float32 bits of z << 32 | point index; positive floats order like their
bits) gives each pixel's depth and its winning point in one pass.

A plain z-buffer lets far points leak through the holes between sparse near points (where the
view is closer to a surface than the captures were, S has fewer points than pixels), so the
3×3 neighbourhood is used as a depth test (`depth_test="between"`, the default): a winner is
dropped when, along one of the four directions through its pixel (row, column, two diagonals),
the z-buffer is nearer by more than `tolerance_m + tolerance_per_m2 · z²` on *both* sides —
it sits in a hole of a nearer surface. Requiring both sides keeps the background pixels next
to a silhouette edge (a plain 3×3 minimum, `depth_test="min"`, erodes them: 0.85 % of a
capture rendered from its own pose, against 0.006 %), and the z² term admits grazing surfaces,
whose depth changes by ~z²/(f·h) per pixel. The neighbourhood is only this test: the output is
the original surviving points, one per pixel at most, like the real sensor — constant-depth
splats that *fill* holes corrupt grazing surfaces (§10). `splat_radius_px = 0` is the plain
z-buffer, which gives a capture rendered from its own pose back exactly.

Per view the work is O(points in the frustum): S is bucketed into 0.3 m cells once, and each
view gathers only the cells whose bounding sphere meets its frustum. The loop is over views;
nothing loops over points or pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from n2m_drake.perception.camera import CameraIntrinsics

# Bumped whenever the same S, camera, settings and pose render other points: cached renders
# (`data.view_cache`, the training views) are keyed by it.
RENDER_VERSION = 1
_EMPTY_KEY = np.iinfo(np.int64).max
_INDEX_MASK = np.int64(0xFFFFFFFF)


@dataclass(frozen=True)
class CameraModel:
    """The head camera as the augmentation needs it.

    `X_BC` is the depth camera's pose in the planar base frame B (origin on the floor under the
    base, +x forward, +z up), so X_WC = X_WB · X_BC for a base pose (x, y, θ); `z_near_m`,
    `z_far_m` the sensor's valid depth range; `robot_mask` an optional (H, W) bool image, True
    where the robot's own body covers the pixel (nothing of the scene is seen there).
    """

    intrinsics: CameraIntrinsics
    X_BC: np.ndarray
    z_near_m: float = 0.1
    z_far_m: float = 6.0
    robot_mask: np.ndarray | None = None

    def __post_init__(self) -> None:
        X_BC = np.asarray(self.X_BC, dtype=np.float64)
        if X_BC.shape != (4, 4):
            raise ValueError(f"CameraModel.X_BC must be 4×4, got {X_BC.shape}")
        object.__setattr__(self, "X_BC", X_BC)
        if not 0 < self.z_near_m < self.z_far_m:
            raise ValueError(
                f"CameraModel: need 0 < z_near_m < z_far_m, got {self.z_near_m}, {self.z_far_m}"
            )
        if self.robot_mask is not None:
            mask = np.asarray(self.robot_mask, dtype=bool)
            expected = (self.intrinsics.height, self.intrinsics.width)
            if mask.shape != expected:
                raise ValueError(f"CameraModel.robot_mask must be {expected}, got {mask.shape}")
            object.__setattr__(self, "robot_mask", mask)


@dataclass(frozen=True)
class RenderParams:
    """Depth-test settings; see the module docstring. `splat_radius_px` = 1 is the 3×3 test,
    0 a plain z-buffer; `depth_test` is "between" or "min"; `cell_size_m` the culling cells."""

    splat_radius_px: int = 1
    depth_test: str = "between"
    tolerance_m: float = 0.02
    tolerance_per_m2: float = 0.01
    cell_size_m: float = 0.3

    def __post_init__(self) -> None:
        if self.splat_radius_px < 0:
            raise ValueError(f"splat_radius_px must be >= 0, got {self.splat_radius_px}")
        if self.depth_test not in ("between", "min"):
            raise ValueError(f"depth_test must be 'between' or 'min', got {self.depth_test!r}")
        if not self.cell_size_m > 0:
            raise ValueError(f"cell_size_m must be > 0, got {self.cell_size_m}")


@dataclass
class RenderResult:
    """Per view: `indices[v]` the S points that the camera sees (int64, in pixel order) and
    `pixels[v]` their flat pixel indices v · W + u (int32); for the query point (e.g. the
    target): its depth `query_depth_m[v]` (inf when behind the camera), `query_in_image[v]`,
    the minimum of the z-buffer over the 3×3 pixels around it `query_zbuf_m[v]` (inf if empty
    or outside) and `query_on_robot[v]` (its pixel is covered by the robot's body)."""

    indices: list[np.ndarray]
    pixels: list[np.ndarray]
    query_depth_m: np.ndarray
    query_in_image: np.ndarray
    query_zbuf_m: np.ndarray
    query_on_robot: np.ndarray


def _lattice_keys(xyz: np.ndarray, size_m: float) -> np.ndarray:
    """int64 key of the world-anchored cube of side `size_m` holding each point."""
    idx = np.floor(xyz / np.float32(size_m)).astype(np.int64)
    if len(idx):
        idx -= idx.min(axis=0)
    return (idx[:, 0] << 42) | (idx[:, 1] << 21) | idx[:, 2]


def _transform_points(X_AB: np.ndarray, p_B: np.ndarray) -> np.ndarray:
    """X_AB · p for (N, 3) points, row by row: a threaded BLAS call on an (N, 3) × (3, 3)
    product can be 20× slower on a busy 2-core machine (see `perception.cloud`)."""
    out = np.empty(p_B.shape, dtype=np.result_type(p_B.dtype, np.float32))
    for i in range(3):
        out[:, i] = p_B[:, 0] * X_AB[i, 0] + p_B[:, 1] * X_AB[i, 1] + p_B[:, 2] * X_AB[i, 2]
        out[:, i] += X_AB[i, 3]
    return out


def planar_to_matrix4(poses: np.ndarray) -> np.ndarray:
    """(x, y, θ) base poses (3,) or (V, 3) → 4×4 transforms X_WB (4, 4) or (V, 4, 4)."""
    p = np.asarray(poses, dtype=np.float64)
    q = p.reshape(-1, 3)
    c, s = np.cos(q[:, 2]), np.sin(q[:, 2])
    X = np.zeros((len(q), 4, 4))
    X[:, 0, 0], X[:, 0, 1], X[:, 1, 0], X[:, 1, 1] = c, -s, s, c
    X[:, 2, 2] = X[:, 3, 3] = 1.0
    X[:, 0, 3], X[:, 1, 3] = q[:, 0], q[:, 1]
    return X[0] if p.ndim == 1 else X


def snap_to_pixel_rays(
    xyz_W: np.ndarray, pixels: np.ndarray, X_WC: np.ndarray, intrinsics: CameraIntrinsics
) -> np.ndarray:
    """Moves each point onto the ray through its pixel's centre, keeping its z-depth: the
    sampling pattern of the real sensor, which reports the surface on the centre ray."""
    X_CW = np.linalg.inv(X_WC)
    z = (_transform_points(X_CW, np.asarray(xyz_W, dtype=np.float64)))[:, 2]
    v, u = np.divmod(np.asarray(pixels, dtype=np.int64), intrinsics.width)
    p_C = np.stack(
        [
            (u + 0.5 - intrinsics.cx) * (z / intrinsics.fx),
            (v + 0.5 - intrinsics.cy) * (z / intrinsics.fy),
            z,
        ],
        axis=1,
    )
    return _transform_points(X_WC, p_C)


def camera_poses_W(poses_WB: np.ndarray, X_BC: np.ndarray) -> np.ndarray:
    """(V, 4, 4) X_WC = X_WB(pose) · X_BC for base poses (V, 3)."""
    return np.einsum("vij,jk->vik", planar_to_matrix4(np.reshape(poses_WB, (-1, 3))), X_BC)


def _min_filter(z: np.ndarray, radius: int) -> np.ndarray:
    """(…, H, W) minimum over a (2r+1)×(2r+1) window, edges clamped to the image."""
    out = z.copy()
    for axis in (-2, -1):
        src = out.copy()
        n = src.shape[axis]
        for d in range(1, radius + 1):
            lo = [slice(None)] * src.ndim
            hi = [slice(None)] * src.ndim
            lo[axis], hi[axis] = slice(0, n - d), slice(d, n)
            np.minimum(out[tuple(lo)], src[tuple(hi)], out=out[tuple(lo)])
            np.minimum(out[tuple(hi)], src[tuple(lo)], out=out[tuple(hi)])
    return out


class SceneRenderer:
    """Renders a world-frame cloud S (N, 3) from head-camera poses (see the module docstring)."""

    def __init__(
        self, xyz_W: np.ndarray, camera: CameraModel, params: RenderParams | None = None
    ) -> None:
        self.camera = camera
        self.params = params if params is not None else RenderParams()
        xyz = np.asarray(xyz_W, dtype=np.float32).reshape(-1, 3)
        if len(xyz) >= 2**31:
            raise ValueError("SceneRenderer: too many points for 32-bit indices")
        self.num_points = len(xyz)
        # Bucket S into cubes of side cell_size_m, stored cell by cell (each one contiguous run).
        _, cell_id = np.unique(_lattice_keys(xyz, self.params.cell_size_m), return_inverse=True)
        num_cells = int(cell_id.max()) + 1 if len(xyz) else 0
        self._order = np.argsort(cell_id, kind="stable").astype(np.int64)
        self._count = np.bincount(cell_id, minlength=num_cells).astype(np.int64)
        self._start = np.cumsum(self._count) - self._count
        # Rows of the ordered coordinates, contiguous for the per-row transforms.
        ordered = xyz[self._order]
        self._xyz_rows = np.ascontiguousarray(ordered.T)
        if num_cells:
            lo = np.minimum.reduceat(ordered, self._start, axis=0).astype(np.float64)
            hi = np.maximum.reduceat(ordered, self._start, axis=0).astype(np.float64)
        else:
            lo = hi = np.zeros((0, 3))
        self._cell_centre = 0.5 * (lo + hi)
        self._cell_radius = 0.5 * np.linalg.norm(hi - lo, axis=1) + 1e-6
        K = camera.intrinsics
        # Inward unit normals of the four side planes of the frustum, in C: a point p is inside
        # when n · p >= 0 for all four.
        a_lo, a_hi = -K.cx / K.fx, (K.width - K.cx) / K.fx
        b_lo, b_hi = -K.cy / K.fy, (K.height - K.cy) / K.fy
        n = np.array([[1, 0, -a_lo], [-1, 0, a_hi], [0, 1, -b_lo], [0, -1, b_hi]], dtype=float)
        self._planes = n / np.linalg.norm(n, axis=1, keepdims=True)
        self._mask_flat = None if camera.robot_mask is None else camera.robot_mask.reshape(-1)
        # Per-view scratch buffers, reused (a SceneRenderer is not thread-safe).
        self._pad = max(1, self.params.splat_radius_px)
        self._keys = np.empty(K.width * K.height, dtype=np.int64)
        self._padded = np.full(
            (K.height + 2 * self._pad, K.width + 2 * self._pad), np.inf, dtype=np.float32
        )
        self._filled = np.zeros(0, dtype=np.int64)

    def _visible_cells(self, X_CW: np.ndarray) -> np.ndarray:
        """Ids of the cells whose bounding sphere meets the view frustum."""
        c = _transform_points(X_CW, self._cell_centre)
        r = self._cell_radius
        keep = (c[:, 2] + r >= self.camera.z_near_m) & (c[:, 2] - r <= self.camera.z_far_m)
        for n in self._planes:
            keep &= c[:, 0] * n[0] + c[:, 1] * n[1] + c[:, 2] * n[2] >= -r
        return np.flatnonzero(keep)

    def _gather(self, cells: np.ndarray) -> np.ndarray:
        """Ordered-array indices of the points of `cells` (a ragged arange)."""
        counts = self._count[cells]
        total = int(counts.sum())
        if total == 0:
            return np.zeros(0, np.int64)
        ends = np.cumsum(counts)
        shift = np.repeat(self._start[cells] - (ends - counts), counts)
        return np.arange(total, dtype=np.int64) + shift

    def render(self, poses_WB: np.ndarray, p_WQuery: np.ndarray | None = None) -> RenderResult:
        """Renders base poses (V, 3) (camera at X_WB · X_BC). `p_WQuery` (3,) is the point whose
        visibility the caller wants (the target)."""
        X_WC = camera_poses_W(poses_WB, self.camera.X_BC)
        V = len(X_WC)
        result = RenderResult(
            indices=[],
            pixels=[],
            query_depth_m=np.full(V, np.inf),
            query_in_image=np.zeros(V, bool),
            query_zbuf_m=np.full(V, np.inf),
            query_on_robot=np.zeros(V, bool),
        )
        for v in range(V):
            X_CW = np.linalg.inv(X_WC[v])
            index, pixels = self._render_one(X_CW)
            result.indices.append(index)
            result.pixels.append(pixels)
            if p_WQuery is not None:
                self._query(X_CW, np.asarray(p_WQuery, float), result, v)
        return result

    def _render_one(self, X_CW: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        K, cam, prm = self.camera.intrinsics, self.camera, self.params
        W, H = K.width, K.height
        sel = self._gather(self._visible_cells(X_CW))
        # u = fx · (x_C / z_C) + cx rather than (K · p_C)_x / z_C: the rounding error then
        # scales with the distance from the principal point, so on-axis rays land exactly.
        R = X_CW[:3, :3].astype(np.float32)
        t = X_CW[:3, 3].astype(np.float32)
        x, y, z = (row[sel] for row in self._xyz_rows)
        tmp = np.empty_like(x)

        def affine(i: int) -> np.ndarray:
            out = x * R[i, 0]
            np.multiply(y, R[i, 1], out=tmp)
            out += tmp
            np.multiply(z, R[i, 2], out=tmp)
            out += tmp
            out += t[i]
            return out

        zc = affine(2)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            inv_z = np.float32(1.0) / zc
            u = affine(0)
            u *= inv_z
            u *= np.float32(K.fx)
            u += np.float32(K.cx)
            w = affine(1)
            w *= inv_z
            w *= np.float32(K.fy)
            w += np.float32(K.cy)
        # One validity pass (z in range, inside the image), then the flat pixel index, computed
        # in float32 (exact: integers below 2**24).
        np.floor(u, out=u)
        np.floor(w, out=w)
        ok = zc >= np.float32(cam.z_near_m)
        ok &= zc <= np.float32(cam.z_far_m)
        ok &= u >= 0
        ok &= u < W
        ok &= w >= 0
        ok &= w < H
        ok = np.flatnonzero(ok)
        w *= np.float32(W)
        w += u
        pix = w[ok].astype(np.intp)
        # Key: depth bits above, the point's position in `sel` below.
        key = zc[ok].view(np.int32).astype(np.int64)
        key <<= 32
        key |= ok
        buf = self._keys
        buf.fill(_EMPTY_KEY)
        np.minimum.at(buf, pix, key)
        hit = buf != _EMPTY_KEY
        if self._mask_flat is not None:
            # The robot's body hides whatever lies behind its pixels.
            hit &= ~self._mask_flat
        occupied = np.flatnonzero(hit)
        won = buf[occupied]
        z_won = (won >> 32).astype(np.int32).view(np.float32)
        # The z-buffer lives in a padded image (inf border) so that neighbours need no bounds
        # checks; only the pixels written here are reset by the next view.
        R = self._pad
        zflat = self._padded.reshape(-1)
        zflat[self._filled] = np.inf
        q = occupied // W
        q *= 2 * R
        q += occupied
        q += R * (W + 2 * R) + R
        zflat[q] = z_won
        self._filled = q
        r = prm.splat_radius_px
        if r > 0:
            limit = z_won * z_won
            limit *= np.float32(prm.tolerance_per_m2)
            limit += np.float32(prm.tolerance_m)
            np.subtract(z_won, limit, out=limit)
            if prm.depth_test == "min":
                zbuf = self._padded[R : R + H, R : R + W]
                hidden = _min_filter(zbuf, r).reshape(-1)[occupied] < limit
            else:
                hidden = self._between_nearer(zflat, q, limit, r)
            won, occupied = won[~hidden], occupied[~hidden]
        return self._order[sel[won & _INDEX_MASK]], occupied.astype(np.int32)

    def _between_nearer(
        self, zflat: np.ndarray, q: np.ndarray, limit: np.ndarray, r: int
    ) -> np.ndarray:
        """True where a pixel (padded flat index q) has a nearer-than-`limit` pixel within r
        steps on *both* sides along one of the four directions through it (a hole in a nearer
        surface)."""
        Wp = self.camera.intrinsics.width + 2 * self._pad
        hidden = np.zeros(len(q), dtype=bool)
        for step in (1, Wp, Wp + 1, Wp - 1):
            if r == 1:
                both = zflat[q + step] < limit
                both &= zflat[q - step] < limit
            else:
                plus = zflat[q + step] < limit
                minus = zflat[q - step] < limit
                for k in range(2, r + 1):
                    plus |= zflat[q + k * step] < limit
                    minus |= zflat[q - k * step] < limit
                both = plus & minus
            hidden |= both
        return hidden

    def _query(self, X_CW, p_W, result: RenderResult, v: int) -> None:
        """The query point against the z-buffer of the view just rendered."""
        K = self.camera.intrinsics
        p = X_CW[:3, :3] @ p_W + X_CW[:3, 3]
        if p[2] <= 0:
            return
        result.query_depth_m[v] = p[2]
        u = np.floor(K.fx * p[0] / p[2] + K.cx)
        w = np.floor(K.fy * p[1] / p[2] + K.cy)
        if not (0 <= u < K.width and 0 <= w < K.height):
            return
        u, w = int(u), int(w)
        # The 3×3 (at least) window around the pixel, in the padded z-buffer.
        R = self._pad
        r = max(1, self.params.splat_radius_px)
        window = self._padded[R + w - r : R + w + r + 1, R + u - r : R + u + r + 1]
        result.query_in_image[v] = True
        result.query_zbuf_m[v] = float(window.min())
        result.query_on_robot[v] = bool(
            self._mask_flat is not None and self._mask_flat[w * K.width + u]
        )
