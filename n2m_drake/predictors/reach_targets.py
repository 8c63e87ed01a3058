"""The TCP poses a base pose must let the arm reach, per task (for the reachability baseline).

Derived only from what a baseline may know: the target hint ``p_WTarget``, the sensed cloud
(the chip box's long axis, the bin's rim) and the side the robot approaches from (its
current position), plus the geometry the task modules define (grasp height, fist offsets,
push heights). Every TCP pose is top-down with a yaw, like the policies' commands
(:func:`n2m_drake.control.diff_ik.tcp_rotation`); a yaw may be symmetric under a turn by
``yaw_period_rad`` (a parallel grasp or a fist is symmetric under π).

Cloud points in ``exclusions`` are left out of the arm-vs-cloud collision check: the
object the hand is meant to touch (the box between the fingers, the drawer front the fist
pushes and that moves away with it, the box held in the gripper while the robot looks).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from n2m_drake.control.base import wrap_angle
from n2m_drake.perception.cloud import PointCloudXYZRGB
from n2m_drake.tasks.regions import REACHABILITY, Region

# Pick (tasks/pick.py): the expert's approach keyframe is 10 cm above the grasp.
PRE_GRASP_ABOVE_M = 0.10
# Drawer unit (models/scene/drawer_unit.sdf): the handle bar stands 3 cm proud of the front,
# its centre 0.55 m above the floor; the expert pushes at tasks.close_drawer.PUSH_Z_M.
HANDLE_PROUD_M = 0.03
DRAWER_HANDLE_Z_M = 0.55
# The drawer front: 0.55 m wide, z 0.425-0.675 m (0.125 m either side of the handle).
DRAWER_FRONT_HALF_WIDTH_M = 0.275
# Drop: the bin (models/scene/trash_bin.sdf) is 0.36 m wide and 0.40 m tall; release the
# held box (its bottom ~8 cm below the TCP) this far above the rim.
BIN_HALF_WIDTH_M = 0.18
BIN_HEIGHT_M = 0.40
RELEASE_ABOVE_RIM_M = 0.15
# Close door (models/scene/cabinet.sdf): in the door frame D (on the hinge axis, x the front
# face's normal, y along the door toward the handle) the handle stands at this point, and the
# 2 cm panel is the box (centre, half extents) behind the front face.
HANDLE_IN_DOOR_M = np.array([0.03, 0.54, 0.55])
DOOR_PANEL_CENTRE_M = np.array([-0.01, 0.30, 0.40])
DOOR_PANEL_HALF_M = np.array([0.01, 0.30, 0.395])


@dataclass(frozen=True)
class TcpTarget:
    """A top-down TCP pose in the world frame.

    Attributes:
        name: keyframe name (``pre_grasp``, ``grasp``, ``approach``, ``push``, …).
        p_WT: TCP position (3,).
        yaw_W: TCP yaw about world z, or None when any yaw will do (the home yaw is kept).
        yaw_period_rad: the yaw is equivalent under turns by this (π: a parallel grasp).
        slide_axis_W: optional horizontal unit axis along which the point slides toward the
            base's position, by at most ``slide_limit_m`` (the drawer expert pushes off centre
            toward the robot).
    """

    name: str
    p_WT: np.ndarray
    yaw_W: float | None
    yaw_period_rad: float = np.pi
    slide_axis_W: np.ndarray | None = None
    slide_limit_m: float = 0.0


@dataclass(frozen=True)
class ExclusionBox:
    """Cloud points inside this oriented box (centre, axes R_WX as columns, half extents) are
    ignored by the arm-vs-cloud collision check, and also by the footprint check if
    ``footprint`` (a phantom: the box held in the gripper where the robot stood)."""

    p_WX: np.ndarray
    R_WX: np.ndarray
    half_extents_m: np.ndarray
    footprint: bool = False

    def contains(self, xyz_W: np.ndarray) -> np.ndarray:
        local = (np.asarray(xyz_W, dtype=np.float64) - self.p_WX) @ self.R_WX
        return np.all(np.abs(local) <= self.half_extents_m, axis=1)


@dataclass(frozen=True)
class ReachTargets:
    """What the arm must reach for one task, and where to look for base poses.

    Attributes:
        task: task name.
        targets: TCP keyframes, in execution order.
        exclusions: cloud regions ignored by the collision check.
        object_bodies: plant body names the hand is meant to touch (filtered against the hand
            in the Drake cross-check).
        approach_W: horizontal unit vector from the target toward the side the robot stands on.
        standoff_m: the reachability region is centred this far from the target along
            ``approach_W`` (where the task's reference pose stands).
        object_swept: the object is swept away ahead of the hand (the drawer slides in, the
            door swings shut in front of the fist): the Drake cross-check, which sees it only
            where it starts, filters it against the whole arm rather than only the hand.
    """

    task: str
    targets: tuple[TcpTarget, ...]
    exclusions: tuple[ExclusionBox, ...]
    object_bodies: tuple[str, ...]
    approach_W: np.ndarray
    standoff_m: float
    object_swept: bool = False

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(t.name for t in self.targets)

    def in_base_frame(self, X_WB: np.ndarray, home_yaw_B: float) -> tuple[np.ndarray, np.ndarray]:
        """TCP targets in the frame of each candidate base pose.

        Returns (p_BT (N, K, 3), yaw_BT (N, K)); each yaw is the equivalent one (under its
        period) nearest ``home_yaw_B``, the yaw the arm starts at.
        """
        X_WB = np.asarray(X_WB, dtype=np.float64).reshape(-1, 3)
        c, s = np.cos(X_WB[:, 2]), np.sin(X_WB[:, 2])
        p_B, yaw_B = [], []
        for t in self.targets:
            p = np.broadcast_to(t.p_WT, (len(X_WB), 3)).copy()
            if t.slide_axis_W is not None:
                shift = (X_WB[:, :2] - t.p_WT[:2]) @ t.slide_axis_W[:2]
                p[:, :2] += (
                    np.clip(shift, -t.slide_limit_m, t.slide_limit_m)[:, None]
                    * (t.slide_axis_W[:2])
                )
            d = p - np.column_stack([X_WB[:, :2], np.zeros(len(X_WB))])
            p_B.append(
                np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]])
            )
            if t.yaw_W is None:
                yaw_B.append(np.full(len(X_WB), home_yaw_B))
            else:
                period = t.yaw_period_rad
                raw = t.yaw_W - X_WB[:, 2] - home_yaw_B
                yaw_B.append(home_yaw_B + raw - period * np.round(raw / period))
        return np.stack(p_B, axis=1), np.stack(yaw_B, axis=1)

    def exclusion_mask(self, xyz_W: np.ndarray, footprint: bool = False) -> np.ndarray:
        """(N,) True for cloud points that the arm's (or, with ``footprint``, the base's)
        collision check ignores."""
        mask = np.zeros(len(xyz_W), dtype=bool)
        for box in self.exclusions:
            if box.footprint or not footprint:
                mask |= box.contains(xyz_W)
        return mask


def approach_direction(p_WTarget: np.ndarray, X_WB_now: np.ndarray | None) -> np.ndarray:
    """Horizontal unit vector from the target toward the robot's current position
    (world −x when unknown)."""
    if X_WB_now is None:
        return np.array([-1.0, 0.0, 0.0])
    d = np.asarray(X_WB_now[:2], dtype=np.float64) - np.asarray(p_WTarget[:2], dtype=np.float64)
    n = np.linalg.norm(d)
    return np.array([-1.0, 0.0, 0.0]) if n < 1e-9 else np.array([d[0] / n, d[1] / n, 0.0])


def _axes(u_W: np.ndarray) -> np.ndarray:
    """R_WX with x along the horizontal u, z up."""
    x = np.array([u_W[0], u_W[1], 0.0]) / np.linalg.norm(u_W[:2])
    return np.column_stack([x, [-x[1], x[0], 0.0], [0.0, 0.0, 1.0]])


def estimate_long_axis_yaw(
    cloud: PointCloudXYZRGB | None, p_WO: np.ndarray, radius_m: float = 0.12
) -> float | None:
    """World yaw (mod π) of the long horizontal axis of the object around ``p_WO``, from the
    principal axes of its top face in the cloud (the highest points within ``radius_m``; the
    sides are seen only in part, which would bias the axes); None when there are too few
    points or the face is not elongated."""
    if cloud is None or len(cloud) == 0:
        return None
    xyz = cloud.xyz
    d = xyz[:, :2] - p_WO[:2]
    near = (np.einsum("ij,ij->i", d, d) <= radius_m**2) & (np.abs(xyz[:, 2] - p_WO[2]) < 0.15)
    if near.sum() < 20:
        return None
    z = xyz[near, 2]
    top = xyz[near][z >= z.max() - 0.01]
    if len(top) < 10:
        return None
    xy = top[:, :2].astype(np.float64)
    evals, evecs = np.linalg.eigh(np.cov((xy - xy.mean(axis=0)).T))
    if evals[1] < 2.0 * evals[0]:
        return None
    major = evecs[:, 1]
    return float(wrap_angle(np.arctan2(major[1], major[0])))


def pick_targets(p_WTarget, cloud=None, X_WB_now=None) -> ReachTargets:
    """Pre-grasp and grasp of the chip box (``p_WTarget`` = box centre): TCP
    ``GRASP_ABOVE_CENTER_M`` above the centre, fingers across the thin side, i.e. the TCP yaw
    along the box's long axis (from the cloud; else assumed along the approach direction,
    as the scene places it ±30°)."""
    from n2m_drake.tasks.pick import BOX_BODY, GRASP_ABOVE_CENTER_M

    p = np.asarray(p_WTarget, dtype=np.float64)
    u = approach_direction(p, X_WB_now)
    yaw = estimate_long_axis_yaw(cloud, p)
    if yaw is None:
        yaw = float(np.arctan2(u[1], u[0]))
    grasp = p + [0.0, 0.0, GRASP_ABOVE_CENTER_M]
    return ReachTargets(
        task="pick",
        targets=(
            TcpTarget("pre_grasp", grasp + [0.0, 0.0, PRE_GRASP_ABOVE_M], yaw),
            TcpTarget("grasp", grasp, yaw),
        ),
        # Covers the 5 × 15 × 10 cm box at any yaw (half diagonal in xy 8 cm).
        exclusions=(ExclusionBox(p, np.eye(3), np.array([0.10, 0.10, 0.08])),),
        object_bodies=(BOX_BODY,),
        approach_W=u,
        # A comfortable reach in front of the box (not the task's reference pose, which
        # the baseline does not know).
        standoff_m=0.55,
    )


def close_drawer_targets(p_WTarget, cloud=None, X_WB_now=None) -> ReachTargets:
    """Fist approach and push of the drawer (``p_WTarget`` = handle centre), as the expert
    does: below the handle, off centre toward the robot, from the open front (opening
    unknown: the middle of the reset range) to just past closed. The front's normal comes
    from the drawer front in the cloud (else the front is assumed to face the robot's
    current position)."""
    from n2m_drake.tasks import close_drawer as cd

    p = np.asarray(p_WTarget, dtype=np.float64)
    n = approach_direction(p, X_WB_now)
    front = estimate_front_normal(cloud, p, n)
    n = n if front is None else front
    lateral = np.array([-n[1], n[0], 0.0])
    opening = float(np.mean(cd.OPENING_RANGE_M))
    face_open = p - HANDLE_PROUD_M * n + [0.0, 0.0, cd.PUSH_Z_M - DRAWER_HANDLE_Z_M]
    face_closed = face_open - (opening + cd.PUSH_PAST_CLOSED_M) * n
    approach = cd.fist_push_target(face_open, -n, 0.0, cd.APPROACH_CLEARANCE_M)
    push = cd.fist_push_target(face_closed, -n, 0.0, 0.0)
    slide = {"slide_axis_W": lateral, "slide_limit_m": cd.PUSH_MAX_Y_M}
    swept_centre = 0.5 * (face_open + face_closed)
    return ReachTargets(
        task="close_drawer",
        targets=(
            TcpTarget("approach", approach[:3], float(approach[3]), **slide),
            TcpTarget("push", push[:3], float(push[3]), **slide),
        ),
        # The part of the drawer the fist pushes in: its front, whole (the hand stands above
        # the fist, up to the front's top edge), and its sides, over the push depth.
        exclusions=(
            ExclusionBox(
                np.array([*swept_centre[:2], p[2]]),
                _axes(n),
                np.array([0.5 * opening + 0.06, DRAWER_FRONT_HALF_WIDTH_M + 0.03, 0.16]),
            ),
        ),
        object_bodies=(cd.DRAWER_BODY,),
        approach_W=n,
        standoff_m=0.5,
        object_swept=True,
    )


def drop_targets(p_WTarget, cloud=None, X_WB_now=None, p_BHomeTcp=None) -> ReachTargets:
    """Release of the held box over the bin (``p_WTarget`` = the bin): TCP
    ``RELEASE_ABOVE_RIM_M`` above the rim (the highest cloud point over the bin; else the
    bin's height above the target), any yaw. The held box, seen in the cloud where the
    gripper holds it at the current pose, is excluded (``p_BHomeTcp``: home TCP in B)."""
    p = np.asarray(p_WTarget, dtype=np.float64)
    u = approach_direction(p, X_WB_now)
    rim_z = p[2] + BIN_HEIGHT_M if p[2] < 0.1 else p[2]
    if cloud is not None and len(cloud):
        xyz = cloud.xyz
        over = np.all(np.abs(xyz[:, :2] - p[:2]) <= BIN_HALF_WIDTH_M + 0.02, axis=1)
        over &= xyz[:, 2] < p[2] + 1.0
        if over.sum() >= 20:
            rim_z = float(np.percentile(xyz[over, 2], 99.5))
    exclusions = []
    if X_WB_now is not None and p_BHomeTcp is not None:
        c, s = np.cos(X_WB_now[2]), np.sin(X_WB_now[2])
        held = np.array(
            [
                X_WB_now[0] + c * p_BHomeTcp[0] - s * p_BHomeTcp[1],
                X_WB_now[1] + s * p_BHomeTcp[0] + c * p_BHomeTcp[1],
                p_BHomeTcp[2] - 0.03,
            ]
        )
        exclusions.append(ExclusionBox(held, np.eye(3), np.array([0.12, 0.12, 0.10]), True))
    return ReachTargets(
        task="drop",
        targets=(TcpTarget("release", np.array([p[0], p[1], rim_z + RELEASE_ABOVE_RIM_M]), None),),
        exclusions=tuple(exclusions),
        object_bodies=("chip_box_link",),
        approach_W=u,
        standoff_m=0.55,
    )


def _vertical_face(
    cloud: PointCloudXYZRGB | None, p_W: np.ndarray, radius_m: float, dz_m: tuple[float, float]
) -> tuple[np.ndarray, np.ndarray] | None:
    """(centre xy, unit long axis xy) of the cloud's points within ``radius_m`` (horizontally)
    of ``p_W`` and ``dz_m`` of its height, when they form an elongated vertical face (at
    least 30 points, variance ratio >= 4); else None."""
    if cloud is None or len(cloud) == 0:
        return None
    xyz = cloud.xyz
    d = xyz[:, :2] - p_W[:2]
    dz = xyz[:, 2] - p_W[2]
    near = (np.einsum("ij,ij->i", d, d) <= radius_m**2) & (dz > dz_m[0]) & (dz < dz_m[1])
    if near.sum() < 30:
        return None
    xy = xyz[near, :2].astype(np.float64)
    centre = xy.mean(axis=0)
    evals, evecs = np.linalg.eigh(np.cov((xy - centre).T))
    return (centre, evecs[:, 1]) if evals[1] >= 4.0 * evals[0] else None


def estimate_front_normal(
    cloud: PointCloudXYZRGB | None, p_W: np.ndarray, toward_W: np.ndarray
) -> np.ndarray | None:
    """Horizontal unit normal (world) of the vertical face around ``p_W`` (a handle: the
    drawer's front), on the side of ``toward_W`` (where the robot stands); None when the
    cloud shows no such face."""
    face = _vertical_face(cloud, p_W, 0.25, (-0.12, 0.12))
    if face is None:
        return None
    normal = np.array([face[1][1], -face[1][0], 0.0])
    return normal if normal[:2] @ toward_W[:2] >= 0 else -normal


def estimate_door_normal(
    cloud: PointCloudXYZRGB | None, p_WHandle: np.ndarray
) -> np.ndarray | None:
    """Horizontal unit normal (world) of the door's front face, from the panel's points in
    the cloud around the handle: the panel runs from the handle to the hinge, so the points'
    long horizontal axis is the door and their mean lies on the hinge side (the handle is
    6 cm from the free edge). None when there are too few points or they are not elongated."""
    face = _vertical_face(cloud, p_WHandle, 0.3, (-0.45, 0.2))
    if face is None:
        return None
    centre, along = face
    toward_handle = float(along @ (p_WHandle[:2] - centre))
    if abs(toward_handle) < 0.05:
        return None
    hinge_to_handle = along * np.sign(toward_handle)
    return np.array([hinge_to_handle[1], -hinge_to_handle[0], 0.0])  # turned by −90°


def _rot_z(angle_rad: float) -> np.ndarray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def close_door_targets(p_WTarget, cloud=None, X_WB_now=None) -> ReachTargets:
    """The close_door expert's keyframes (`tasks.close_door.DoorSweepExpert`), from its own
    `door_push_target`: over the door's top edge, down to the front face short by the approach
    clearance, then the fist on the face ``PUSH_RADIUS_M`` from the hinge, swept along the arc
    from the open door to just past closed (``SWEEP_END_RAD``). ``p_WTarget`` is the handle;
    the face's normal comes from the door panel in the cloud (else the face is assumed to
    look at the robot's current position), and the opening, unknown, is the middle of the
    reset range."""
    from n2m_drake.tasks import close_door as cd

    p = np.asarray(p_WTarget, dtype=np.float64)
    u = approach_direction(p, X_WB_now)
    normal = estimate_door_normal(cloud, p)
    normal = u if normal is None else normal
    R_WD = _axes(normal)  # x: the face's normal, y: toward the handle
    p_WH = p - R_WD @ HANDLE_IN_DOOR_M  # the door frame's origin, on the hinge axis
    opening = float(np.mean(cd.OPENING_RANGE_RAD))
    # The door turns about −z of the carcass frame C: R_CD = Rz(−q). door_push_target reads
    # the carcass orientation and the hinge from its observation; here they are in world.
    frame = {"R_BC": R_WD @ _rot_z(opening), "p_BH": p_WH}

    def keyframe(name: str, angle_rad: float, clearance_m: float = 0.0) -> TcpTarget:
        x = cd.door_push_target(frame, angle_rad, 0.0, clearance_m)
        return TcpTarget(name, x[:3], float(x[3]))

    descend = keyframe("descend", opening, cd.APPROACH_CLEARANCE_M)
    over = TcpTarget("over", descend.p_WT * [1, 1, 0] + [0, 0, cd.OVER_DOOR_TCP_Z_M], descend.yaw_W)
    sweep = [
        keyframe("sweep_start", opening - cd.SWEEP_LEAD_RAD),
        keyframe("sweep_middle", 0.5 * (opening + cd.SWEEP_END_RAD)),
        keyframe("sweep_end", cd.SWEEP_END_RAD),
    ]
    return ReachTargets(
        task="close_door",
        targets=(over, descend, *sweep),
        # The open door's panel, which the fist pushes away (generous across the face: the
        # normal may be an assumption).
        exclusions=(
            ExclusionBox(
                p_WH + R_WD @ DOOR_PANEL_CENTRE_M,
                R_WD,
                DOOR_PANEL_HALF_M + [0.08, 0.05, 0.05],
            ),
        ),
        object_bodies=(cd.DOOR_BODY,),
        approach_W=normal,
        # The reference pose stands ~0.35 m from the handle, inside the region around here.
        standoff_m=0.55,
        object_swept=True,
    )


# -- where to look: the design's regions, centred in front of the target -------------------


def region_frame(p_WTarget, approach_W, standoff_m) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(centre xy, axis u, lateral axis) of a region centred standoff_m in front of the target."""
    u = np.asarray(approach_W[:2], dtype=np.float64)
    return np.asarray(p_WTarget[:2]) + standoff_m * u, u, np.array([-u[1], u[0]])


def sample_region_facing(
    rng, num, p_WTarget, approach_W, standoff_m, region: Region = REACHABILITY
):
    """``num`` poses uniform in the region (square around the centre ∩ disc around the
    target), each facing the target ± the region's yaw range."""
    centre, u, lat = region_frame(p_WTarget, approach_W, standoff_m)
    out = []
    while sum(len(o) for o in out) < num:
        ab = rng.uniform(-0.5, 0.5, (2 * num, 2)) * region.side_m
        xy = centre + ab[:, :1] * u + ab[:, 1:] * lat
        if region.radius_m is not None:
            xy = xy[np.linalg.norm(xy - p_WTarget[:2], axis=1) <= region.radius_m]
        out.append(xy)
    xy = np.concatenate(out)[:num]
    d = np.asarray(p_WTarget[:2]) - xy
    yaw = np.arctan2(d[:, 1], d[:, 0]) + np.radians(
        rng.uniform(-region.yaw_deg, region.yaw_deg, num)
    )
    return np.column_stack([xy, np.arctan2(np.sin(yaw), np.cos(yaw))])


def in_region_facing(poses, p_WTarget, approach_W, standoff_m, region: Region = REACHABILITY):
    """(N,) whether poses lie in the region that `sample_region_facing` draws from."""
    poses = np.atleast_2d(poses)
    centre, u, lat = region_frame(p_WTarget, approach_W, standoff_m)
    d = poses[:, :2] - centre
    ok = (np.abs(d @ u) <= 0.5 * region.side_m + 1e-9) & (
        np.abs(d @ lat) <= 0.5 * region.side_m + 1e-9
    )
    if region.radius_m is not None:
        ok &= np.linalg.norm(poses[:, :2] - p_WTarget[:2], axis=1) <= region.radius_m + 1e-9
    to_target = p_WTarget[:2] - poses[:, :2]
    bearing = np.arctan2(to_target[:, 1], to_target[:, 0]) - poses[:, 2]
    bearing = np.arctan2(np.sin(bearing), np.cos(bearing))
    return ok & (np.abs(bearing) <= np.radians(region.yaw_deg) + 1e-9)


_TASKS = {
    "pick": pick_targets,
    "close_drawer": close_drawer_targets,
    "drop": drop_targets,
    "close_door": close_door_targets,
}


def reach_targets(
    task: str,
    p_WTarget: np.ndarray,
    cloud: PointCloudXYZRGB | None = None,
    X_WB_now: np.ndarray | None = None,
    p_BHomeTcp: np.ndarray | None = None,
) -> ReachTargets:
    """The task's TCP targets for a target hint (see the per-task functions)."""
    if task not in _TASKS:
        raise ValueError(f"no reach targets for task {task!r}; known: {', '.join(sorted(_TASKS))}")
    if p_WTarget is None:
        raise ValueError(f"reach targets for {task!r} need the target hint p_WTarget")
    if task == "drop":
        return drop_targets(p_WTarget, cloud, X_WB_now, p_BHomeTcp)
    return _TASKS[task](p_WTarget, cloud, X_WB_now)


def task_names() -> list[str]:
    return sorted(_TASKS)
