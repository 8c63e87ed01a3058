"""Pick: lift the chip box ≥ 10 cm above the table top and hold it there for 1 s.

Scene (``diagrams/pick.yaml``): a table whose front faces the robot, placed in
the room within ±0.2 × ±0.4 m and ±30° (so only the table and the box locate the
task, not the walls), and the chip box standing on it, randomized over a
0.2 × 0.8 m band of the top 0.15–0.35 m behind the front edge with ±30° yaw.

Reference pose (where the demonstrations start, the Oracle's pose): the box stands
``REFERENCE_P_BO`` = (0.52, +0.18) m in the base frame — ahead and off to the left, the
side of the mast camera the policies see through — with the base turned
``REFERENCE_YAW_FROM_TABLE_DEG`` = −10° from squarely facing the table, so the box lies
~19° off the base's heading. Why there: an operator teaching a pick would park where the
arm works comfortably and the policy camera (on the mast's left, looking 15° inward) has the
box near the image centre, not where a passer-by would stand; a person asked where to park
picks "0.5 m in front, facing it" (the Heuristic), which is ~0.2 m and ~20° from this pose —
outside the basin that demonstrations from here teach. The preference is therefore real but
not guessable, as the paper's operators found (they needed several tries to learn theirs).
Demonstrations start within ±8 cm in depth, ±12 cm laterally and ±10° of it
(`PickTask.demo_spread`): RoboCasa-like, wider along the table than toward it, because the
table edge is 0.15–0.35 m in front of the box (the box band above) and a deeper spread would
start the base against it.
"""

from __future__ import annotations

import numpy as np

from n2m_drake.control.base import wrap_angle
from n2m_drake.policies.expert import Keyframe, KeyframeExpert
from n2m_drake.tasks.base import Task, TaskMonitor, TaskStatus

BOX_BODY = "chip_box_link"
BOX_HALF_HEIGHT_M = 0.05
# Reference: the box at this position in the base frame (x ahead, y left), the base heading
# turned this far from facing the table squarely (see the module docstring).
REFERENCE_P_BO = (0.52, 0.18)
REFERENCE_YAW_FROM_TABLE_DEG = -10.0
# TCP above the box centre at the grasp: the hand clears the box top by ~1 cm.
GRASP_ABOVE_CENTER_M = 0.03
LIFT_HEIGHT_M = 0.10
HOLD_S = 1.0
# A grasp that closed on nothing: the fingers are nearly shut (the box is 5 cm thick) while
# the box still stands on the table, for this long. Learned policies that miss do not reopen,
# so the trial is ended as a detected failure instead of running to the timeout.
MISSED_WIDTH_M = 0.01
MISSED_FOR_S = 0.5


def grasp_yaw(R_BO, current_yaw: float) -> float:
    """TCP yaw that closes the fingers along the box's thin (x) axis, nearest ``current_yaw``.

    The TCP's y axis (finger motion) at yaw φ is (sin φ, −cos φ); it must be
    parallel to the box x axis (angle ψ), so φ = ψ + π/2 (mod π).
    """
    x_axis = R_BO[:, 0]
    psi = np.arctan2(x_axis[1], x_axis[0])
    base = psi + np.pi / 2
    return float(current_yaw + wrap_angle(2 * (base - current_yaw)) / 2)


def X_BO_from_poses(X_WO, X_WB) -> tuple[np.ndarray, np.ndarray]:
    """(p_BO, R_BO) of a world pose in the planar base frame [x, y, θ]."""
    c, s = np.cos(X_WB[2]), np.sin(X_WB[2])
    R_WB = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    p = R_WB.T @ (X_WO.translation() - np.array([X_WB[0], X_WB[1], 0.0]))
    return p, R_WB.T @ X_WO.rotation().matrix()


class PickMonitor(TaskMonitor):
    def __init__(self, station, context, timeout_s):
        super().__init__(station, timeout_s)
        plant = station.plant
        plant_context = plant.GetMyContextFromRoot(context)
        self._box = plant.GetBodyByName(BOX_BODY)
        self._table_z = (
            plant.GetFrameByName("top_center").CalcPoseInWorld(plant_context).translation()[2]
        )
        self._lifted_since = None
        self._was_lifted = False
        self._fingers = [
            plant.GetJointByName(name, station.arm_instance).position_start()
            for name in ("panda_finger_joint1", "panda_finger_joint2")
        ]
        self._shut_since = None

    def box_height(self, context) -> float:
        """Height of the box bottom above the table top (m)."""
        plant_context = self.station.plant.GetMyContextFromRoot(context)
        z = self.station.plant.EvalBodyPoseInWorld(plant_context, self._box).translation()[2]
        return z - BOX_HALF_HEIGHT_M - self._table_z

    def finger_width(self, context) -> float:
        """Opening between the two fingers (m)."""
        q = self.station.plant.GetPositions(self.station.plant.GetMyContextFromRoot(context))
        return float(sum(q[i] for i in self._fingers))

    def task_status(self, context) -> TaskStatus:
        t = context.get_time()
        h = self.box_height(context)
        if h < -0.1:
            return TaskStatus(True, False, "object_dropped")
        if h < 0.02 and self.finger_width(context) < MISSED_WIDTH_M:
            self._shut_since = t if self._shut_since is None else self._shut_since
            if t - self._shut_since >= MISSED_FOR_S:
                return TaskStatus(True, False, "grasp_missed")
        else:
            self._shut_since = None
        if h >= LIFT_HEIGHT_M:
            self._was_lifted = True
            self._lifted_since = t if self._lifted_since is None else self._lifted_since
            if t - self._lifted_since >= HOLD_S - 1e-9:
                return TaskStatus(True, True, None)
        else:
            self._lifted_since = None
            if self._was_lifted and h < 0.02:
                return TaskStatus(True, False, "object_dropped")
        return TaskStatus()


class PickTask(Task):
    name = "pick"
    timeout_s = 12.0
    demo_spread = (0.08, 0.12, 10.0)

    def _box_pose(self, station, context):
        plant = station.plant
        return plant.EvalBodyPoseInWorld(
            plant.GetMyContextFromRoot(context), plant.GetBodyByName(BOX_BODY)
        )

    def target_position(self, station, context) -> np.ndarray:
        return self._box_pose(station, context).translation().copy()

    def reference_poses(self, station, context) -> np.ndarray:
        plant_context = station.plant.GetMyContextFromRoot(context)
        R_WT = station.plant.GetFrameByName("top_center").CalcPoseInWorld(plant_context).rotation()
        # The table's front (+x of its top frame) faces the robot.
        n = R_WT.col(0)
        theta = float(
            wrap_angle(np.arctan2(-n[1], -n[0]) + np.radians(REFERENCE_YAW_FROM_TABLE_DEG))
        )
        c, s = np.cos(theta), np.sin(theta)
        p_BO = np.asarray(REFERENCE_P_BO)
        p = self.target_position(station, context)[:2] - np.array([[c, -s], [s, c]]) @ p_BO
        return np.array([[p[0], p[1], theta]])

    def make_monitor(self, station, context) -> PickMonitor:
        return PickMonitor(station, context, self.timeout_s)

    def privileged_observation(self, station, body_poses, X_WB) -> dict:
        X_WO = body_poses[int(station.plant.GetBodyByName(BOX_BODY).index())]
        p_BO, R_BO = X_BO_from_poses(X_WO, X_WB)
        return {"p_BO": p_BO, "R_BO": R_BO}

    def make_expert(self, station) -> KeyframeExpert:
        def keyframes(obs, tcp):
            p, R = obs["p_BO"], obs["R_BO"]
            yaw = grasp_yaw(R, tcp[3])
            grasp = np.array([p[0], p[1], p[2] + GRASP_ABOVE_CENTER_M, yaw])
            return [
                Keyframe("approach", grasp + [0, 0, 0.10, 0], gripper_close=0, tol_m=0.01),
                Keyframe("descend", grasp, gripper_close=0, tol_m=0.006),
                Keyframe("close", None, gripper_close=1, settle=True),
                Keyframe("lift", grasp + [0, 0, 0.20, 0], gripper_close=1, tol_m=0.01),
                Keyframe("hold", None, gripper_close=1),
            ]

        return KeyframeExpert(keyframes)
