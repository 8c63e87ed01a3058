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
