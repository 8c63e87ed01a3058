"""Pinhole intrinsics of the head camera, independent of Drake.

The defaults are the design's camera (§2): 320×240, fx = fy = 100.7, cx = 160, cy = 120
(the paper's intrinsics, ~115° horizontal field of view). Pixel conventions follow Drake's
`RgbdSensor`: pixel column u covers [u, u + 1) in image coordinates, so a pixel's centre is at
u + 0.5; the camera frame C has +z forward, +x right, +y down.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

DEFAULT_WIDTH = 320
DEFAULT_HEIGHT = 240
DEFAULT_FOCAL_PX = 100.7


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics in pixels (no distortion, like Drake's `CameraInfo`)."""

    width: int = DEFAULT_WIDTH
    height: int = DEFAULT_HEIGHT
    fx: float = DEFAULT_FOCAL_PX
    fy: float = DEFAULT_FOCAL_PX
    cx: float = DEFAULT_WIDTH / 2.0
    cy: float = DEFAULT_HEIGHT / 2.0

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise ValueError(
                f"CameraIntrinsics: width/height must be > 0, got {self.width}×{self.height}"
            )
        if not (self.fx > 0 and self.fy > 0):
            raise ValueError(
                f"CameraIntrinsics: fx, fy must be > 0, got fx={self.fx}, fy={self.fy}"
            )

    @classmethod
    def from_drake(cls, camera_info: Any) -> CameraIntrinsics:
        """Copies a `pydrake.systems.sensors.CameraInfo` (duck-typed, so no import is needed)."""
        return cls(
            width=int(camera_info.width()),
            height=int(camera_info.height()),
            fx=float(camera_info.focal_x()),
            fy=float(camera_info.focal_y()),
            cx=float(camera_info.center_x()),
            cy=float(camera_info.center_y()),
        )

    def to_drake(self) -> Any:
        """Returns the equivalent `pydrake.systems.sensors.CameraInfo`."""
        from pydrake.systems.sensors import CameraInfo

        return CameraInfo(self.width, self.height, self.fx, self.fy, self.cx, self.cy)

    @property
    def K(self) -> np.ndarray:
        """The 3×3 intrinsic matrix (float64), as in Drake's `CameraInfo.intrinsic_matrix()`."""
        return np.array(
            [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], dtype=np.float64
        )

    @property
    def fov_x_rad(self) -> float:
        """Full horizontal field of view (radians)."""
        return 2.0 * math.atan2(self.width, 2.0 * self.fx)

    @property
    def fov_y_rad(self) -> float:
        """Full vertical field of view (radians)."""
        return 2.0 * math.atan2(self.height, 2.0 * self.fy)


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
    z = p_C[2]
    if z <= 0:
        return "out_of_image"
    u = math.floor(intrinsics.fx * p_C[0] / z + intrinsics.cx)
    v = math.floor(intrinsics.fy * p_C[1] / z + intrinsics.cy)
    if not (0 <= u < intrinsics.width and 0 <= v < intrinsics.height):
        return "out_of_image"
    if not depth_range_m[0] <= z <= depth_range_m[1]:
        return "out_of_range"
    window = depth[max(v - 1, 0) : v + 2, max(u - 1, 0) : u + 2]
    if float(np.min(window)) < z - occlusion_tolerance_m:
        return "occluded"
    return None
