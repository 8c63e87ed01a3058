"""The paper's randomization regions around a reference pose (design §3), as samplers.

All poses are base poses [x, y, θ] in the world frame; every sampler draws from
the given ``numpy.random.Generator`` only, so a seed fixes the draw.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from n2m_drake.control.base import wrap_angle


@dataclass(frozen=True)
class Region:
    """A square of side ``side_m`` centred on the reference pose (axes of the reference
    frame), yaw within ±``yaw_deg``, optionally intersected with a disc of
    ``radius_m`` around the target."""

    name: str
    side_m: float
    yaw_deg: float
    radius_m: float | None = None


COLLECTION = Region("collection", side_m=0.4, yaw_deg=15.0)
REACHABILITY = Region("reachability", side_m=1.0, yaw_deg=30.0, radius_m=1.0)
TASK_AREA = Region("task_area", side_m=2.0, yaw_deg=30.0)
# Where a policy with a realistic basin should still succeed: the paper's policies succeeded
# in 20 of 26 attempts over this square around the demonstrations' pose.
BASIN = Region("basin", side_m=0.2, yaw_deg=10.0)
REGIONS = {r.name: r for r in (COLLECTION, REACHABILITY, TASK_AREA, BASIN)}


def sample_region(
    region: Region,
    X_WRef: np.ndarray,
    rng: np.random.Generator,
    num: int,
    *,
    p_WTarget: np.ndarray | None = None,
    accept: Callable[[np.ndarray], np.ndarray] | None = None,
    max_tries: int = 200,
) -> np.ndarray:
    """Draws ``num`` poses uniformly from ``region`` around the reference pose ``X_WRef``.

    ``accept`` (poses (N,3) → bool (N,)) filters candidates (e.g. collision-free,
    target visible). Raises RuntimeError if too few are accepted after
    ``max_tries`` batches, rather than looping forever.
    """
    X_WRef = np.asarray(X_WRef, dtype=float)
    if region.radius_m is not None and p_WTarget is None:
        raise ValueError(f"region {region.name!r} needs the target position")
    out = []
    cos, sin = np.cos(X_WRef[2]), np.sin(X_WRef[2])
    for _ in range(max_tries):
        batch = max(num * 2, 16)
        u = rng.uniform(-0.5, 0.5, (batch, 2)) * region.side_m
        dyaw = np.radians(rng.uniform(-region.yaw_deg, region.yaw_deg, batch))
        poses = np.column_stack(
            [
                X_WRef[0] + cos * u[:, 0] - sin * u[:, 1],
                X_WRef[1] + sin * u[:, 0] + cos * u[:, 1],
                wrap_angle(X_WRef[2] + dyaw),
            ]
        )
        keep = np.ones(batch, dtype=bool)
        if region.radius_m is not None:
            keep &= np.linalg.norm(poses[:, :2] - p_WTarget[:2], axis=1) <= region.radius_m
        if accept is not None:
            keep &= accept(poses)
        out.extend(poses[keep])
        if len(out) >= num:
            return np.array(out[:num])
    raise RuntimeError(
        f"region {region.name!r}: only {len(out)} of {num} poses accepted after {max_tries} batches"
    )


def offset_pose(X_WRef, dx_m: float = 0.0, dy_m: float = 0.0, dyaw_rad: float = 0.0) -> np.ndarray:
    """The reference pose moved by (dx, dy) in its own frame and turned by dyaw."""
    x, y, theta = X_WRef
    c, s = np.cos(theta), np.sin(theta)
    return np.array(
        [x + c * dx_m - s * dy_m, y + s * dx_m + c * dy_m, wrap_angle(theta + dyaw_rad)]
    )


def target_in_view(p_WTarget, max_bearing_deg: float = 50.0, min_distance_m: float = 0.3):
    """An ``accept`` filter: the target lies within ±max_bearing of the base heading.

    The head camera's horizontal field of view is ~115°, so 50° keeps the
    target inside the image with a margin (the paper's "target visible").
    """

    def accept(poses: np.ndarray) -> np.ndarray:
        d = np.asarray(p_WTarget[:2]) - poses[:, :2]
        bearing = wrap_angle(np.arctan2(d[:, 1], d[:, 0]) - poses[:, 2])
        far_enough = np.linalg.norm(d, axis=1) >= min_distance_m
        return (np.abs(bearing) <= np.radians(max_bearing_deg)) & far_enough

    return accept
