"""Close door: push the hinged cabinet door to within 5° of closed.

Scene (``diagrams/close_door.yaml``): a cabinet whose front (+x of its carcass
frame C) faces the robot, with a counter welded beside its hinge side; both are
randomized together in position and yaw. At reset the door is swung open by a
random 1.0–1.4 rad. The door (``door_hinge``, axis −z of C through the front's
−y edge) swings outward toward the robot; its front face, which passes through
the hinge axis, trails when it closes, so the robot stands on that side, in
front of the counter, and pushes the front face with a fist along the arc.

The expert (:class:`DoorSweepExpert`) moves over and down to the front face,
then sweeps: every step its target is the fist on the face at radius
``PUSH_RADIUS_M`` rotated ``SWEEP_LEAD_RAD`` further shut than the door's
current angle, so the targets follow the arc rather than being latched.
"""

from __future__ import annotations

import numpy as np

from n2m_drake.control.base import wrap_angle
from n2m_drake.policies.expert import bounded_delta, tcp_from_proprio
from n2m_drake.tasks.base import Task, TaskMonitor, TaskStatus
from n2m_drake.tasks.close_drawer import fist_push_target
from n2m_drake.tasks.pick import X_BO_from_poses

CABINET_INSTANCE = "cabinet"
CARCASS_BODY = "carcass_link"
DOOR_BODY = "door"
DOOR_JOINT = "door_hinge"
HANDLE_FRAME = "door_handle"
OPENING_RANGE_RAD = (1.0, 1.4)
CLOSED_TOL_RAD = np.radians(5.0)
SETTLED_RATE_RADPS = 0.1
# Reference pose: base origin relative to the hinge axis, and base yaw, in the carcass
# frame C; it stays clear of the door opened up to 1.4 rad and of the counter.
REFERENCE_FROM_HINGE_C = (0.675, -0.10)
REFERENCE_YAW_C_RAD = np.radians(150.0)
# The fist pushes the front face this far from the hinge (the handle is at 0.54 m),
# at this height (the door spans z 0.005–0.795).
PUSH_RADIUS_M = 0.22
PUSH_Z_M = 0.60
# Above the door's top edge (0.795 m) with the fingertips, for moving over it.
OVER_DOOR_TCP_Z_M = 0.88
APPROACH_CLEARANCE_M = 0.05
SWEEP_LEAD_RAD = 0.15
# The sweep target never goes past this angle (just beyond closed: holds it shut).
SWEEP_END_RAD = -0.05


def door_angle(X_WC, X_WD) -> float:
    """Opening angle of the door (rad, 0 = closed, > 0 open) from carcass and door poses.

    The hinge axis is −z of C, so the door's rotation relative to C is Rz(−q).
    """
    R = (X_WC.inverse() @ X_WD).rotation().matrix()
    return float(-np.arctan2(R[1, 0], R[0, 0]))


def door_push_target(obs, angle_rad: float, current_yaw: float, clearance_m: float = 0.0):
    """TCP target (base frame) putting the fist on the front face turned to ``angle_rad``."""
    R_BC, p_BH = obs["R_BC"], obs["p_BH"]
    s, c = np.sin(angle_rad), np.cos(angle_rad)
    # In C: the door runs from the hinge along (sin q, cos q); its front normal is
    # (cos q, −sin q); closing moves the face against that normal.
    p_contact = p_BH + R_BC @ [PUSH_RADIUS_M * s, PUSH_RADIUS_M * c, PUSH_Z_M]
    u = R_BC @ [-c, s, 0.0]
    return fist_push_target(p_contact, u, current_yaw, clearance_m)


class DoorSweepExpert:
    """Scripted door closer: ``over`` → ``descend`` (latched targets) → ``sweep`` (tracked).

    Phases advance when the TCP is within ``tol_m`` / ``tol_yaw_rad`` of the
    phase's target (state-based). The gripper stays closed throughout (a fist).
    Needs only the privileged observation entries, not the station.
    """

    uses_image = False
    PHASES = ("over", "descend", "sweep")

    def __init__(self, max_step_m: float = 0.03, max_step_yaw_rad: float = 0.1):
        self.max_step_m = max_step_m
        self.max_step_yaw_rad = max_step_yaw_rad
        self.tol_m = 0.015
        self.tol_yaw_rad = 0.1
        self.reset()

    def reset(self) -> None:
        self.phase = 0
        self.phase_name = self.PHASES[0]
        self._latched = None

    def _latched_target(self, obs, tcp) -> np.ndarray:
        pre = door_push_target(obs, obs["door_angle_rad"], tcp[3], APPROACH_CLEARANCE_M)
        if self.phase_name == "over":
            pre[2] = max(tcp[2], OVER_DOOR_TCP_Z_M)
        return pre

    def act(self, obs: dict) -> np.ndarray:
        tcp = tcp_from_proprio(obs["proprio"])
        if self.phase_name != "sweep":
            if self._latched is None:
                self._latched = self._latched_target(obs, tcp)
            target = self._latched
            reached = (
                np.linalg.norm(target[:3] - tcp[:3]) <= self.tol_m
                and abs(wrap_angle(target[3] - tcp[3])) <= self.tol_yaw_rad
            )
            if reached:
                self.phase += 1
                self.phase_name = self.PHASES[self.phase]
                self._latched = None
                return self.act(obs)
        else:
            angle = max(obs["door_angle_rad"] - SWEEP_LEAD_RAD, SWEEP_END_RAD)
            target = door_push_target(obs, angle, tcp[3])
        motion = bounded_delta(tcp, target, self.max_step_m, self.max_step_yaw_rad)
        return np.concatenate([motion, [1.0]]).astype(np.float32)


class CloseDoorMonitor(TaskMonitor):
    def __init__(self, station, context, timeout_s):
        super().__init__(station, timeout_s)
        instance = station.plant.GetModelInstanceByName(CABINET_INSTANCE)
        self._joint = station.plant.GetJointByName(DOOR_JOINT, instance)

    def angle(self, context) -> float:
        return self._joint.get_angle(self.station.plant.GetMyContextFromRoot(context))

    def task_status(self, context) -> TaskStatus:
        plant_context = self.station.plant.GetMyContextFromRoot(context)
        q = self._joint.get_angle(plant_context)
        rate = self._joint.get_angular_rate(plant_context)
        # Settled, so a door swinging through the band does not count.
        if q <= CLOSED_TOL_RAD and abs(rate) <= SETTLED_RATE_RADPS:
            return TaskStatus(True, True, None)
        return TaskStatus()


class CloseDoorTask(Task):
    name = "close_door"
    timeout_s = 12.0
    #: Pick's spread: ±8 cm in depth, ±12 cm along the front, ±10°. The door opened near its
    #: widest (1.4 rad) reaches the base's front corner when the base also stands forward and
    #: turned toward it: 2 of 300 uniform starts (seeds 0–299) start in contact with it; they
    #: are failed demonstrations (``start_in_collision``), which behaviour cloning skips.
    demo_spread = (0.08, 0.12, 10.0)

    def _bodies(self, station):
        plant = station.plant
        instance = plant.GetModelInstanceByName(CABINET_INSTANCE)
        return (
            plant.GetBodyByName(CARCASS_BODY, instance),
            plant.GetBodyByName(DOOR_BODY, instance),
        )

    def target_position(self, station, context) -> np.ndarray:
        plant = station.plant
        frame = plant.GetFrameByName(HANDLE_FRAME, plant.GetModelInstanceByName(CABINET_INSTANCE))
        return frame.CalcPoseInWorld(plant.GetMyContextFromRoot(context)).translation().copy()

    def reference_poses(self, station, context) -> np.ndarray:
        plant = station.plant
        plant_context = plant.GetMyContextFromRoot(context)
        carcass, door = self._bodies(station)
        X_WC = plant.EvalBodyPoseInWorld(plant_context, carcass)
        # The door frame's origin is on the hinge axis whatever the door angle.
        p_WH = plant.EvalBodyPoseInWorld(plant_context, door).translation()
        R_WC = X_WC.rotation().matrix()
        p = p_WH + R_WC @ [*REFERENCE_FROM_HINGE_C, 0.0]
        yaw_WC = float(np.arctan2(R_WC[1, 0], R_WC[0, 0]))
        return np.array([[p[0], p[1], float(wrap_angle(yaw_WC + REFERENCE_YAW_C_RAD))]])

    def reset(self, station, context, rng: np.random.Generator) -> None:
        plant = station.plant
        joint = plant.GetJointByName(DOOR_JOINT, plant.GetModelInstanceByName(CABINET_INSTANCE))
        plant_context = plant.GetMyMutableContextFromRoot(context)
        joint.set_angle(plant_context, rng.uniform(*OPENING_RANGE_RAD))
        joint.set_angular_rate(plant_context, 0.0)

    def make_monitor(self, station, context) -> CloseDoorMonitor:
        return CloseDoorMonitor(station, context, self.timeout_s)

    def privileged_observation(self, station, body_poses, X_WB) -> dict:
        carcass, door = self._bodies(station)
        X_WC, X_WD = body_poses[int(carcass.index())], body_poses[int(door.index())]
        _, R_BC = X_BO_from_poses(X_WC, X_WB)
        p_BH, _ = X_BO_from_poses(X_WD, X_WB)
        return {"R_BC": R_BC, "p_BH": p_BH, "door_angle_rad": door_angle(X_WC, X_WD)}

    def make_expert(self, station) -> DoorSweepExpert:
        return DoorSweepExpert()
