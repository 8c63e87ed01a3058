"""Plain-Python pieces of the sequencer: its modes, the map it plans in, navigation end poses,
scene-change detection and robot–scene contacts (unit-testable without a Diagram)."""

from __future__ import annotations

import enum
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from n2m_drake.perception.cloud import DepthView, PointCloudXYZRGB
from n2m_drake.perception.occupancy import OccupancyGrid
from n2m_drake.planning.trajectory import BaseTrajectory
from n2m_drake.tasks.regions import TASK_AREA, sample_region, target_in_view


class Mode(enum.IntEnum):
    """The sequencer's discrete mode (design §7)."""

    NAVIGATE = 0
    PERCEIVE = 1
    PREDICT = 2
    REPOSITION = 3
    MANIPULATE = 4
    DONE = 5
    FAILED = 6


TERMINAL = (Mode.DONE, Mode.FAILED)


@dataclass
class StageRecord:
    """What happened in one stage (JSON-ready through `to_dict`).

    ``outcome`` is ``success``, ``failed`` or ``not_reached`` (an earlier stage failed);
    ``failed_in`` names the mode that failed, ``reason`` why. ``times_s`` holds the simulated
    seconds spent per mode, ``wall_s`` the wall seconds of perception, prediction and
    planning calls. ``reference_*``: the demonstrations' reference pose nearest to the
    predicted pose (the stage task's, in this scene) and how far the prediction is from it
    (planar m, |yaw| deg) — whether the predictor stood the base in the policy's basin.
    """

    stage: str
    predictor: str
    outcome: str = "not_reached"
    failed_in: str | None = None
    reason: str | None = None
    times_s: dict = field(default_factory=dict)
    wall_s: dict = field(default_factory=dict)
    navigation_pose: list | None = None
    predicted_pose: list | None = None
    reference_pose: list | None = None
    reference_dist_m: float | None = None
    reference_yaw_deg: float | None = None
    base_error_m: float | None = None
    plans: list = field(default_factory=list)
    predictions: int = 0
    repredicted_pose: list | None = None
    moved_again: bool = False
    replans: int = 0
    base_motion_checks: int = 0
    base_motion_contacts: int = 0
    first_contact: str | None = None

    def to_dict(self) -> dict:
        return dict(self.__dict__)


class SceneMap:
    """The occupancy grid the base plans in: the union of the clouds captured so far.

    A captured cloud may carry the held object (it rides with the gripper, the robot's own
    pixels are already masked): points within `held_radius_m` of the gripper position given
    with the cloud are dropped. Each `add` bumps `version`.
    """

    def __init__(self, resolution_m: float = 0.02, held_radius_m: float = 0.2):
        self.resolution_m = resolution_m
        self.held_radius_m = held_radius_m
        self._xyz: list[np.ndarray] = []
        self.version = 0
        self._grid: OccupancyGrid | None = None

    def add(self, cloud: PointCloudXYZRGB, p_W_gripper: np.ndarray | None = None) -> None:
        xyz = np.asarray(cloud.xyz, dtype=np.float32).reshape(-1, 3)
        xyz = xyz[np.isfinite(xyz).all(axis=1)]
        if p_W_gripper is not None:
            far = np.linalg.norm(xyz - np.asarray(p_W_gripper, np.float32), axis=1)
            xyz = xyz[far > self.held_radius_m]
        self._xyz.append(xyz)
        self._grid = None
        self.version += 1

    @property
    def grid(self) -> OccupancyGrid:
        if self._grid is None:
            xyz = np.concatenate(self._xyz) if self._xyz else np.zeros((0, 3), np.float32)
            self._grid = OccupancyGrid.from_cloud(xyz, resolution_m=self.resolution_m)
        return self._grid


@dataclass
class Stage:
    """A stage as the sequencer needs it: the task object and its predictor's label."""

    task: object
    predictor: str


@dataclass
class SequenceState:
    """The sequencer's abstract state (small: the map and planner tables are attributes)."""

    records: list[StageRecord]
    entered: bool = False
    trajectory: BaseTrajectory | None = None
    trajectory_t0: float = 0.0
    hold_pose: np.ndarray = field(default_factory=lambda: np.zeros(3))
    target_pose: np.ndarray | None = None
    view: DepthView | None = None
    view_points: np.ndarray | None = None
    last_view_t: float = 0.0
    repredicted: bool = False  # this stage's second prediction (`repredict_m`) is asked for


def capture_view(station, root_context) -> tuple[PointCloudXYZRGB, DepthView]:
    """The head camera's cloud (robot pixels masked) and its DepthView, rendered now in
    `root_context` (one render: the camera's output ports are cached in the context)."""
    return station.capture_cloud(root_context), station.head_depth_view(root_context)


def sample_navigation_pose(
    X_WRef: np.ndarray,
    p_WTarget: np.ndarray,
    checker,
    rng: np.random.Generator,
    sees_target: Callable[[np.ndarray], bool] | None = None,
) -> np.ndarray | None:
    """A navigation end pose: uniform in the stage's task area (design §3: 2 × 2 m, ±30°
    around the reference pose), the target within the camera's bearing, the footprint free in
    `checker` and, with `sees_target` (pose → bool), the target seen from there (the
    sequencer renders the head camera: `Station.target_visibility`); None when the area holds
    none."""
    in_view = target_in_view(p_WTarget)

    def accept(poses):
        keep = in_view(poses) & checker.are_free(poses)
        if sees_target is not None:
            for i in np.flatnonzero(keep):
                keep[i] = sees_target(poses[i])
        return keep

    try:
        return sample_region(TASK_AREA, X_WRef, rng, 1, p_WTarget=p_WTarget, accept=accept)[0]
    except RuntimeError:
        return None


def nearest_reference(X_WB, references_WB) -> tuple[np.ndarray, float, float]:
    """The reference pose (rows of `references_WB`, [x, y, θ]) nearest to the planar pose
    `X_WB` by position, with the distance (m) and the absolute yaw difference (deg)."""
    refs = np.asarray(references_WB, dtype=np.float64).reshape(-1, 3)
    pose = np.asarray(X_WB, dtype=np.float64)
    dist = np.hypot(refs[:, 0] - pose[0], refs[:, 1] - pose[1])
    i = int(np.argmin(dist))
    yaw = np.angle(np.exp(1j * (pose[2] - refs[i, 2])))
    return refs[i], float(dist[i]), float(abs(np.degrees(yaw)))


def scene_changes(
    before: DepthView,
    cloud_before: np.ndarray,
    after: DepthView,
    cloud_after: np.ndarray,
    margin_m: float = 0.05,
) -> int:
    """Points that appeared (in the later cloud, seen through by the earlier view) plus points
    that vanished (in the earlier cloud, seen through by the later view). A static scene gives
    ~0 from any two viewpoints: a real surface occludes every ray that reaches it, so no view
    sees past it; a new viewpoint only adds points the earlier one did not look at."""
    appeared = before.seen_through(cloud_after, margin_m).sum()
    vanished = after.seen_through(cloud_before, margin_m).sum()
    return int(appeared + vanished)


def points_near(cloud: PointCloudXYZRGB, p_W: np.ndarray, radius_m: float) -> np.ndarray:
    """The cloud's finite points above the floor (z ≥ 5 cm) within `radius_m` of p_W in xy."""
    xyz = np.asarray(cloud.xyz, dtype=np.float64).reshape(-1, 3)
    keep = np.isfinite(xyz).all(axis=1) & (xyz[:, 2] >= 0.05)
    keep &= np.hypot(xyz[:, 0] - p_W[0], xyz[:, 1] - p_W[1]) <= radius_m
    return xyz[keep]


def robot_scene_contact(contact_results, plant, robot_bodies: set, allowed: set) -> str | None:
    """Names the first point contact between a robot body not in `allowed` (body indices)
    and a body outside the robot, from the simulator's ContactResults; None if none."""
    for i in range(contact_results.num_point_pair_contacts()):
        info = contact_results.point_pair_contact_info(i)
        a, b = int(info.bodyA_index()), int(info.bodyB_index())
        for robot_body, other in ((a, b), (b, a)):
            if robot_body in robot_bodies and robot_body not in allowed:
                if other not in robot_bodies:
                    names = [plant.get_body(info.bodyA_index()).name(),
                             plant.get_body(info.bodyB_index()).name()]  # fmt: skip
                    return f"{names[0]}-{names[1]}"
    return None
