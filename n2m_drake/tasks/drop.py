"""Drop: the chip box, held in the gripper at the start, ends inside the bin.

Scene (``diagrams/drop.yaml``): an open trash bin (inner 0.33 × 0.33 m, rim at
0.40 m) randomized in position and yaw. At reset the box is put between the
closed fingers of the arm at home — its thin (x) axis along the fingers'
closing axis, the TCP ``GRASP_ABOVE_CENTER_M`` above its centre, as the pick
expert grasps it — and the gripper is commanded closed from the start
(``gripper_start_width_m: 0``), so friction alone holds it, as after a pick.

Reference pose (where the demonstrations start, the Oracle's pose): *beside* the bin, not in
front of it. The base heads the way the bin's front (+x of its opening frame) faces, turned
back toward it, and stands off to the bin's right so that the opening's centre lies at
``REFERENCE_P_BN`` = (0.50, +0.32) m in the base frame: ahead and 33° to the left, the side
of the mast camera the policies see through (the bin fills the image's lower left), the hand
reaching over the bin without the arm crossing the base. Why there: an operator who has just
picked an object from a table keeps it on the arm's side and drives up alongside the bin, so
the hand does not sweep the box across the base's front; a person asked where to park picks
"0.5 m in front, facing it" (the Heuristic), which puts the bin straight ahead: 33° of
heading and ≥ 0.1 m from this pose. Measured, the CNN taught here succeeds from there too
(``artifacts/reposition/drop.json``): its basin in bearing is wider than the demos' ±10°, and
drop is limited by reach (over the task area the expert itself succeeds from few poses).
Demonstrations start within ±8 cm in depth, ±12 cm laterally and ±10° of it
(`DropTask.demo_spread`, the pick task's spread): the bin is 0.59 m from the arm's base, so
the hand reaches it from every start, and the base's front corner stays ≥ 8 cm clear of the
bin over the whole spread (checked in ``tests/tasks/test_tasks_drop.py``).

The bin is randomized (``diagrams/drop.yaml``) over a region that contains the bin placements
of ``diagrams/pick_drop.yaml``, so the drop policy and the drop N2M model are trained on the
layouts the full sequence uses. The expert carries the box over the opening, opens the
gripper and pulls the hand up.
"""

from __future__ import annotations

import numpy as np
from pydrake.math import RigidTransform, RotationMatrix

from n2m_drake.control.ik import TCP_FRAME
from n2m_drake.policies.expert import Keyframe, KeyframeExpert
from n2m_drake.station import FINGER_JOINTS
from n2m_drake.tasks.base import Task, TaskMonitor, TaskStatus
from n2m_drake.tasks.pick import BOX_BODY, GRASP_ABOVE_CENTER_M, X_BO_from_poses

OPENING_FRAME = "opening_center"
BOX_HALF_HEIGHT_M = 0.05
BOX_HALF_THICKNESS_M = 0.025
# Each finger this far open at reset: 0.2 mm clear of the box, so the start is
# penetration-free; the closed-gripper command then squeezes it within a few ms.
START_FINGER_M = BOX_HALF_THICKNESS_M + 0.0002
# Inner half-width of the bin (outer 0.36 m, 1.5 cm walls).
BIN_INNER_HALF_M = 0.165
# Reference: the opening's centre at this position in the base frame (x ahead, y left), the
# base heading along the bin's inward normal (see the module docstring).
REFERENCE_P_BN = (0.50, 0.32)
# Release with the box bottom this far above the rim.
RELEASE_ABOVE_RIM_M = 0.08
RETREAT_UP_M = 0.15
SETTLED_SPEED_MPS = 0.05
SETTLED_RATE_RADPS = 0.5


def X_WO_held(X_WT: RigidTransform) -> RigidTransform:
    """Pose of the box held top-down at TCP pose ``X_WT`` (box x along the TCP's y axis)."""
    R_WT = X_WT.rotation().matrix()
    R_WO = np.column_stack([R_WT[:, 1], R_WT[:, 0], -R_WT[:, 2]])
    p_WO = X_WT.translation() + GRASP_ABOVE_CENTER_M * R_WT[:, 2]
    return RigidTransform(RotationMatrix(R_WO), p_WO)


class DropMonitor(TaskMonitor):
    def __init__(self, station, context, timeout_s):
        super().__init__(station, timeout_s)
        plant = station.plant
        self._box = plant.GetBodyByName(BOX_BODY)
        self._X_WN = plant.GetFrameByName(OPENING_FRAME).CalcPoseInWorld(
            plant.GetMyContextFromRoot(context)
        )

    def box_in_opening_frame(self, context) -> np.ndarray:
        """Box centre in the bin's opening frame (z = 0 at the rim, x/y across the opening)."""
        plant = self.station.plant
        X_WO = plant.EvalBodyPoseInWorld(plant.GetMyContextFromRoot(context), self._box)
        return self._X_WN.inverse() @ X_WO.translation()

    def box_touches_robot(self, context) -> bool:
        plant = self.station.plant
        results = plant.get_contact_results_output_port().Eval(plant.GetMyContextFromRoot(context))
        box = int(self._box.index())
        for i in range(results.num_point_pair_contacts()):
            info = results.point_pair_contact_info(i)
            a, b = int(info.bodyA_index()), int(info.bodyB_index())
            if box in (a, b) and (a if b == box else b) in self._robot:
                return True
        return False

    def task_status(self, context) -> TaskStatus:
        p = self.box_in_opening_frame(context)
        inside_xy = bool(np.all(np.abs(p[:2]) <= BIN_INNER_HALF_M))
        if p[2] < 0.0 and not inside_xy and not self.box_touches_robot(context):
            # Below the rim, not in the opening and not held: on the floor or falling past.
            return TaskStatus(True, False, "object_dropped")
        if not (inside_xy and p[2] < 0.0):
            return TaskStatus()
        plant = self.station.plant
        V = plant.EvalBodySpatialVelocityInWorld(plant.GetMyContextFromRoot(context), self._box)
        settled = (
            np.linalg.norm(V.translational()) <= SETTLED_SPEED_MPS
            and np.linalg.norm(V.rotational()) <= SETTLED_RATE_RADPS
        )
        if settled and not self.box_touches_robot(context):
            return TaskStatus(True, True, None)
        return TaskStatus()


class DropTask(Task):
    name = "drop"
    timeout_s = 8.0
    demo_spread = (0.08, 0.12, 10.0)

    def _opening_pose(self, station, context) -> RigidTransform:
        plant = station.plant
        return plant.GetFrameByName(OPENING_FRAME).CalcPoseInWorld(
            plant.GetMyContextFromRoot(context)
        )

    def target_position(self, station, context) -> np.ndarray:
        return self._opening_pose(station, context).translation().copy()

    def reference_poses(self, station, context) -> np.ndarray:
        X_WN = self._opening_pose(station, context)
        n = X_WN.rotation().col(0)[:2]
        theta = float(np.arctan2(-n[1], -n[0]))
        c, s = np.cos(theta), np.sin(theta)
        p = X_WN.translation()[:2] - np.array([[c, -s], [s, c]]) @ np.asarray(REFERENCE_P_BN)
        return np.array([[p[0], p[1], theta]])

    def reset(self, station, context, rng: np.random.Generator) -> None:
        plant = station.plant
        plant_context = plant.GetMyMutableContextFromRoot(context)
        for name in FINGER_JOINTS:
            joint = plant.GetJointByName(name, station.arm_instance)
            joint.set_translation(plant_context, START_FINGER_M)
            joint.set_translation_rate(plant_context, 0.0)
        X_WT = plant.GetFrameByName(TCP_FRAME, station.arm_instance).CalcPoseInWorld(plant_context)
        # In world, whatever frame the box's joint hangs from (pick_drop's layout parents it
        # to the table top).
        station.set_free_body_pose_in_world(context, BOX_BODY, X_WO_held(X_WT))

    def make_monitor(self, station, context) -> DropMonitor:
        return DropMonitor(station, context, self.timeout_s)

    def privileged_observation(self, station, body_poses, X_WB) -> dict:
        plant = station.plant
        X_WO = body_poses[int(plant.GetBodyByName(BOX_BODY).index())]
        opening = plant.GetFrameByName(OPENING_FRAME)
        X_WN = body_poses[int(opening.body().index())] @ opening.GetFixedPoseInBodyFrame()
        p_BO, R_BO = X_BO_from_poses(X_WO, X_WB)
        p_BN, R_BN = X_BO_from_poses(X_WN, X_WB)
        return {"p_BO": p_BO, "R_BO": R_BO, "p_BN": p_BN, "R_BN": R_BN}

    def make_expert(self, station) -> KeyframeExpert:
        def keyframes(obs, tcp):
            # Carry the box (not the TCP) over the bin centre: robust to a slipped grasp.
            p_box, p_rim = obs["p_BO"], obs["p_BN"]
            carry = tcp.copy()
            carry[:2] += p_rim[:2] - p_box[:2]
            carry[2] += p_rim[2] + RELEASE_ABOVE_RIM_M - (p_box[2] - BOX_HALF_HEIGHT_M)
            return [
                Keyframe("carry", carry, gripper_close=1, tol_m=0.01),
                Keyframe("release", None, gripper_close=0, settle=True),
                Keyframe("retreat", tcp + [0, 0, RETREAT_UP_M, 0], gripper_close=0),
                Keyframe("hold", None, gripper_close=0),
            ]

        return KeyframeExpert(keyframes)
