"""Depth images to world-frame XYZRGB clouds, and the cloud container itself.

Conventions (design §2, §10 pitfalls):
- depth is Drake's z-depth image (H×W or H×W×1 float32, metres): `inf` beyond the sensor's range
  and 0 below it; both (and NaN) are dropped.
- pixel column u covers [u, u + 1): back-projection uses the pixel centre u + 0.5 and projection
  uses `floor`, so pixel → point → pixel is exact (a half-pixel error is ~1 cm at 2 m).
- the camera frame C is Drake's optical frame: +z forward, +x right, +y down.
- `pixel_index` is the row-major flat index v * W + u.
"""

from __future__ import annotations

import io
import os
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.ndimage import minimum_filter

from n2m_drake.perception.camera import CameraIntrinsics
from n2m_drake.runs import write_atomic

NPZ_FORMAT_VERSION = 1


def as_matrix4(X: Any) -> np.ndarray:
    """Returns a 4×4 float64 homogeneous transform from a numpy array or a pydrake
    `RigidTransform` (anything with `GetAsMatrix4()`)."""
    if hasattr(X, "GetAsMatrix4"):
        X = X.GetAsMatrix4()
    X = np.asarray(X, dtype=np.float64)
    if X.shape != (4, 4):
        raise ValueError(f"expected a 4×4 transform, got shape {X.shape}")
    return X


def _apply_transform(X_AB: Any, p_BP: np.ndarray) -> np.ndarray:
    """p_AP = X_AB · p_BP for (N, 3) points, computed in float64, returned as float32."""
    X = as_matrix4(X_AB)
    p = np.asarray(p_BP, dtype=np.float64).reshape(-1, 3)
    # Written out per row rather than `p @ R.T`: a threaded BLAS call on an (N, 3) × (3, 3)
    # product was 20× slower on a busy 2-core machine (36 ms vs 1.5 ms for 62k points).
    out = np.empty((len(p), 3), dtype=np.float32)
    for i in range(3):
        out[:, i] = p[:, 0] * X[i, 0] + p[:, 1] * X[i, 1] + p[:, 2] * X[i, 2] + X[i, 3]
    return out


@dataclass(eq=False)
class PointCloudXYZRGB:
    """An (N, 3) float32 position array with (N, 3) uint8 colours, in whatever frame the caller
    says (world frame unless named otherwise). Arrays are validated and made contiguous."""

    xyz: np.ndarray
    rgb: np.ndarray

    def __post_init__(self) -> None:
        xyz = np.ascontiguousarray(self.xyz, dtype=np.float32).reshape(-1, 3)
        rgb = np.asarray(self.rgb)
        if rgb.size == 0 and len(xyz) == 0:
            rgb = np.zeros((0, 3), dtype=np.uint8)
        if rgb.ndim != 2 or rgb.shape[1] != 3 or len(rgb) != len(xyz):
            raise ValueError(
                f"PointCloudXYZRGB: rgb must be (N, 3) with N = {len(xyz)}, got {rgb.shape}"
            )
        if rgb.dtype != np.uint8:
            if (
                np.issubdtype(rgb.dtype, np.floating)
                or rgb.min(initial=0) < 0
                or rgb.max(initial=0) > 255
            ):
                raise ValueError(
                    f"PointCloudXYZRGB: rgb must be uint8 in [0, 255], got {rgb.dtype}"
                )
            rgb = rgb.astype(np.uint8)
        self.xyz = xyz
        self.rgb = np.ascontiguousarray(rgb)

    @classmethod
    def empty(cls) -> PointCloudXYZRGB:
        """A cloud with no points."""
        return cls(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8))

    def __len__(self) -> int:
        return len(self.xyz)

    @staticmethod
    def concatenate(clouds: Sequence[PointCloudXYZRGB]) -> PointCloudXYZRGB:
        """All points of `clouds`, in order (all must be in the same frame)."""
        if len(clouds) == 0:
            return PointCloudXYZRGB.empty()
        return PointCloudXYZRGB(
            np.concatenate([c.xyz for c in clouds]), np.concatenate([c.rgb for c in clouds])
        )

    def transformed(self, X_AB: Any) -> PointCloudXYZRGB:
        """This cloud (expressed in B) expressed in A: p_AP = X_AB · p_BP. Colours are copied."""
        return PointCloudXYZRGB(_apply_transform(X_AB, self.xyz), self.rgb.copy())

    def select(self, index_or_mask: np.ndarray) -> PointCloudXYZRGB:
        """The points picked by an index array or a bool mask (a copy)."""
        index = np.asarray(index_or_mask) if not isinstance(index_or_mask, slice) else None
        if index is not None and index.dtype == bool:
            if index.shape != (len(self),):
                raise IndexError(f"a mask of {index.shape} for a cloud of {len(self)} points")
            # `take` on the mask's indices: the same points, ~10x cheaper than boolean
            # indexing of the (N, 3) arrays when few are kept (N2M's crop of a 50k-point view).
            index = np.flatnonzero(index)
        if index is None or not np.issubdtype(index.dtype, np.integer):
            return PointCloudXYZRGB(self.xyz[index_or_mask], self.rgb[index_or_mask])
        return PointCloudXYZRGB(self.xyz.take(index, axis=0), self.rgb.take(index, axis=0))

    def to_npz(self, path: str | os.PathLike) -> None:
        """Writes the cloud atomically (temp file in the same folder, fsync, `os.replace`), so a
        reader never sees a partial file. Keys: `format_version`, `xyz`, `rgb`."""
        buffer = io.BytesIO()
        np.savez(buffer, format_version=np.int64(NPZ_FORMAT_VERSION), xyz=self.xyz, rgb=self.rgb)
        write_atomic(path, buffer.getvalue())

    @classmethod
    def from_npz(cls, path: str | os.PathLike) -> PointCloudXYZRGB:
        """Reads a file written by `to_npz`. A missing file raises FileNotFoundError; a corrupt,
        truncated or foreign file raises ValueError naming the file."""
        path = Path(path)
        if not path.exists():
            raise FileNotFoundError(f"point cloud file not found: {path}")
        try:
            with np.load(path, allow_pickle=False) as data:
                missing = {"format_version", "xyz", "rgb"} - set(data.files)
                if missing:
                    raise ValueError(f"missing keys {sorted(missing)}")
                version = int(data["format_version"])
                if version != NPZ_FORMAT_VERSION:
                    raise ValueError(
                        f"format_version {version}, this code reads {NPZ_FORMAT_VERSION}"
                    )
                return cls(data["xyz"], data["rgb"])
        except (ValueError, OSError, EOFError, KeyError, zipfile.BadZipFile) as e:
            raise ValueError(f"{path}: not a readable point-cloud npz ({e})") from e

    def to_drake(self) -> Any:
        """A `pydrake.perception.PointCloud` with XYZs | RGBs fields (3×N storage)."""
        from pydrake.perception import BaseField, Fields, PointCloud

        pc = PointCloud(len(self), Fields(BaseField.kXYZs | BaseField.kRGBs))
        pc.mutable_xyzs()[:] = self.xyz.T
        pc.mutable_rgbs()[:] = self.rgb.T
        return pc

    @classmethod
    def from_drake(cls, point_cloud: Any) -> PointCloudXYZRGB:
        """Copies a `pydrake.perception.PointCloud`, dropping non-finite points (Drake's
        `DepthImageToPointCloud` marks invalid pixels with NaN/inf). Without an RGBs field the
        colours are 0."""
        xyz = np.asarray(point_cloud.xyzs(), dtype=np.float32).T
        if point_cloud.has_rgbs():
            rgb = np.asarray(point_cloud.rgbs(), dtype=np.uint8).T
        else:
            rgb = np.zeros((len(xyz), 3), dtype=np.uint8)
        finite = np.isfinite(xyz).all(axis=1)
        return cls(xyz[finite], rgb[finite])


def _image_array(image: Any) -> np.ndarray:
    """A numpy view of an image: a numpy array as is, or a pydrake `Image*` via `.data`."""
    if isinstance(image, np.ndarray):
        return image
    return np.asarray(image.data) if hasattr(image, "data") else np.asarray(image)


def _depth_2d(depth: np.ndarray, intrinsics: CameraIntrinsics) -> np.ndarray:
    depth = _image_array(depth)
    if depth.ndim == 3 and depth.shape[2] == 1:
        depth = depth[:, :, 0]
    expected = (intrinsics.height, intrinsics.width)
    if depth.shape != expected:
        raise ValueError(f"depth image must be {expected} (H, W), got {depth.shape}")
    return depth


def depth_to_points_C(
    depth: np.ndarray, intrinsics: CameraIntrinsics
) -> tuple[np.ndarray, np.ndarray]:
    """Back-projects a z-depth image (numpy array or pydrake `ImageDepth32F`) into the camera
    frame C.

    Returns `points_C` (N, 3) float32 and `pixel_index` (N,) int64 (row-major v * W + u) for
    the pixels with a finite depth > 0; inf (beyond range), 0 (below range) and NaN are dropped.
    Pixel (u, v) is back-projected through its centre (u + 0.5, v + 0.5).
    """
    depth = _depth_2d(depth, intrinsics)
    z_flat = depth.reshape(-1)
    # `z > 0` is False for NaN; `isfinite` drops +inf.
    valid = np.isfinite(z_flat) & (z_flat > 0)
    pixel_index = np.flatnonzero(valid)
    z = z_flat[pixel_index].astype(np.float64)
    v, u = np.divmod(pixel_index, intrinsics.width)
    x = (u + 0.5 - intrinsics.cx) * (z / intrinsics.fx)
    y = (v + 0.5 - intrinsics.cy) * (z / intrinsics.fy)
    points_C = np.stack([x, y, z], axis=1).astype(np.float32)
    return points_C, pixel_index.astype(np.int64)


def project_points_to_pixels(
    points_C: np.ndarray, intrinsics: CameraIntrinsics
) -> tuple[np.ndarray, np.ndarray]:
    """Projects camera-frame points to integer pixels, the inverse of `depth_to_points_C`.

    Returns `uv` (N, 2) int64 as (column u, row v) = floor(f · x / z + c), and `in_image` (N,)
    bool: z > 0 and the pixel lies inside the image. Rows with `in_image` False hold (-1, -1).
    """
    p = np.asarray(points_C, dtype=np.float64).reshape(-1, 3)
    z = p[:, 2]
    in_front = z > 0
    z_safe = np.where(in_front, z, 1.0)
    u = np.floor(intrinsics.fx * p[:, 0] / z_safe + intrinsics.cx)
    v = np.floor(intrinsics.fy * p[:, 1] / z_safe + intrinsics.cy)
    in_image = (
        in_front
        & np.isfinite(u)
        & np.isfinite(v)
        & (u >= 0)
        & (u < intrinsics.width)
        & (v >= 0)
        & (v < intrinsics.height)
    )
    uv = np.full((len(p), 2), -1, dtype=np.int64)
    uv[in_image, 0] = u[in_image].astype(np.int64)
    uv[in_image, 1] = v[in_image].astype(np.int64)
    return uv, in_image


def keep_mask_from_labels(label_image: np.ndarray, excluded_labels: Sequence[int]) -> np.ndarray:
    """H×W bool mask that is False where the label image (H×W or H×W×1 ints, e.g. Drake's
    `label_image_output_port`) holds one of `excluded_labels` (e.g. the robot's own bodies)."""
    label = _image_array(label_image)
    if label.ndim == 3 and label.shape[2] == 1:
        label = label[:, :, 0]
    return ~np.isin(label, np.asarray(list(excluded_labels), dtype=label.dtype))


def depth_rgb_to_cloud_W(
    depth: np.ndarray,
    rgb: np.ndarray,
    intrinsics: CameraIntrinsics,
    X_WC: Any,
    keep_mask: np.ndarray | None = None,
) -> PointCloudXYZRGB:
    """A world-frame XYZRGB cloud from one capture.

    Images may be numpy arrays or pydrake `ImageDepth32F` / `ImageRgba8U` (read via `.data`).
    `depth` as in `depth_to_points_C`; `rgb` H×W×3 or H×W×4 uint8 (alpha ignored); `X_WC` the
    camera pose in world (4×4 array or `RigidTransform`); `keep_mask` an optional H×W bool that
    is False for pixels to drop (the robot's own body, from the label image). Each point keeps
    the colour of the pixel it came from.
    """
    rgb = _image_array(rgb)
    expected = (intrinsics.height, intrinsics.width)
    if rgb.ndim != 3 or rgb.shape[:2] != expected or rgb.shape[2] not in (3, 4):
        raise ValueError(f"rgb image must be {expected} × 3 or 4, got {rgb.shape}")
    points_C, pixel_index = depth_to_points_C(depth, intrinsics)
    if keep_mask is not None:
        keep_mask = np.asarray(keep_mask, dtype=bool)
        if keep_mask.shape != expected:
            raise ValueError(f"keep_mask must be {expected} (H, W), got {keep_mask.shape}")
        keep = keep_mask.reshape(-1)[pixel_index]
        points_C, pixel_index = points_C[keep], pixel_index[keep]
    colours = rgb[:, :, :3].reshape(-1, 3)[pixel_index]
    return PointCloudXYZRGB(_apply_transform(X_WC, points_C), colours.astype(np.uint8))


#: How much nearer than the target the z-buffer around its pixel may be before the target
#: counts as hidden: the training views' rule (`n2m.data.augment.AugmentConfig`,
#: ``occlusion_tolerance_m``; an object's own near face is within ~8 cm of its centre).
TARGET_OCCLUSION_TOLERANCE_M = 0.10


def target_visibility(
    depth_m: np.ndarray,
    X_CW: np.ndarray,
    intrinsics: CameraIntrinsics,
    p_WTarget,
    depth_range_m: tuple[float, float],
    occlusion_tolerance_m: float = TARGET_OCCLUSION_TOLERANCE_M,
) -> str | None:
    """Whether a depth camera sees a world point: None when it does, else why not.

    The rule the training viewpoints pass (`n2m.data.augment.select_viewpoints`) applied to a
    real depth image: the point must project inside the image (``"out_of_image"``) within the
    sensor's depth range (``"out_of_range"``), and the z-buffer's minimum over the 3×3 pixels
    around its pixel must not be nearer than the point by more than `occlusion_tolerance_m`
    (``"occluded"``: by the scene or by the robot's own body, which the depth image holds;
    Drake writes 0 for a surface nearer than the range, which counts as occluding).

    Args:
        depth_m: (H, W) z-depth image in metres (Drake's ImageDepth32F: +inf beyond range).
        X_CW: 4×4 pose of the world in the camera frame C (+z forward, +x right, +y down).
        intrinsics: the camera's pinhole intrinsics (H × W must match `depth_m`).
        p_WTarget: (3,) the world point.
        depth_range_m: (near, far) of the sensor.
    """
    depth = np.asarray(depth_m, dtype=np.float64).reshape(intrinsics.height, intrinsics.width)
    X_CW = np.asarray(X_CW, dtype=np.float64)
    p_C = X_CW[:3, :3] @ np.asarray(p_WTarget, dtype=np.float64) + X_CW[:3, 3]
    uv, in_image = project_points_to_pixels(p_C[None], intrinsics)
    if not in_image[0]:
        return "out_of_image"
    (u, v), z = uv[0], p_C[2]
    if not depth_range_m[0] <= z <= depth_range_m[1]:
        return "out_of_range"
    window = depth[max(v - 1, 0) : v + 2, max(u - 1, 0) : u + 2]
    if float(np.min(window)) < z - occlusion_tolerance_m:
        return "occluded"
    return None


@dataclass
class DepthView:
    """One head-camera depth capture: the z-depth image (m; inf beyond range, 0 below it), the
    world→camera transform and the intrinsics (`Station.head_depth_view` renders one)."""

    depth: np.ndarray
    X_CW: np.ndarray
    intrinsics: CameraIntrinsics

    def target_visibility(self, p_WTarget, depth_range_m: tuple[float, float]) -> str | None:
        """`target_visibility` of a world point in this view: None when it is seen."""
        return target_visibility(self.depth, self.X_CW, self.intrinsics, p_WTarget, depth_range_m)

    def seen_through(self, xyz_W: np.ndarray, margin_m: float) -> np.ndarray:
        """(N,) bool: this view looked *past* each point — the depth along the point's ray,
        even the nearest of the 3 × 3 pixels around it (edges), lies more than `margin_m`
        beyond it — so the point was not there when this view was taken."""
        xyz = np.asarray(xyz_W, dtype=np.float64).reshape(-1, 3)
        p_C = xyz @ self.X_CW[:3, :3].T + self.X_CW[:3, 3]
        uv, in_image = project_points_to_pixels(p_C, self.intrinsics)
        depth = np.where(np.isfinite(self.depth), self.depth, 1e3)
        nearest = minimum_filter(depth, size=3, mode="nearest")
        beyond = np.zeros(len(xyz), dtype=bool)
        d = nearest[uv[in_image, 1], uv[in_image, 0]]
        beyond[in_image] = d > p_C[in_image, 2] + margin_m
        return beyond
