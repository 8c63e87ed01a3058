"""Damped-least-squares differential IK for the Panda's TCP, in the robot base frame B.

Kinematics are evaluated on a private context of the station's plant with the
base at the world origin, so "world" in that context *is* the base frame B:
TCP poses and Jacobians come out directly in B, independent of where the base
stands. Orientation targets are top-down with a yaw about B's z axis; the
policies command (x, y, z, yaw) of the TCP.
"""

from __future__ import annotations

import numpy as np
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.tree import JacobianWrtVariable

from n2m_drake.control.base import wrap_angle
from n2m_drake.control.ik import TCP_FRAME

# Top-down TCP orientation at yaw 0: TCP z along −B_z, x along B_x.
R_DOWN = RotationMatrix(np.diag([1.0, -1.0, -1.0]))


def tcp_rotation(yaw_rad: float) -> RotationMatrix:
    """R_BT of a top-down TCP rotated by ``yaw_rad`` about B's z axis."""
    return RotationMatrix.MakeZRotation(yaw_rad) @ R_DOWN


def tcp_yaw(R_BT: RotationMatrix) -> float:
    """The yaw of a (near) top-down TCP orientation: the angle of its x axis in B's xy plane."""
    x_axis = R_BT.col(0)
    return float(np.arctan2(x_axis[1], x_axis[0]))


def dls_step(J: np.ndarray, twist: np.ndarray, damping: float) -> np.ndarray:
    """dq = Jᵀ (J Jᵀ + λ² I)⁻¹ twist — the damped least-squares joint step."""
    JJt = J @ J.T
    return J.T @ np.linalg.solve(JJt + damping**2 * np.eye(JJt.shape[0]), twist)


class TcpKinematics:
    """FK and Jacobian of the TCP relative to the base, for the 7 arm joints."""

    def __init__(self, plant, arm_instance, base_instance):
        self._plant = plant
        self._context = plant.CreateDefaultContext()
        plant.SetPositions(self._context, base_instance, np.zeros(3))
        self._tcp = plant.GetFrameByName(TCP_FRAME, arm_instance)
        joints = [plant.GetJointByName(f"panda_joint{i}", arm_instance) for i in range(1, 8)]
        self._q_index = np.array([j.position_start() for j in joints])
        self._v_index = np.array([j.velocity_start() for j in joints])
        self.q_lower = np.array([j.position_lower_limits()[0] for j in joints])
        self.q_upper = np.array([j.position_upper_limits()[0] for j in joints])
        self.v_max = np.array([j.velocity_upper_limits()[0] for j in joints])

    def _set(self, q_arm) -> None:
        q = self._plant.GetPositions(self._context)
        q[self._q_index] = q_arm
        self._plant.SetPositions(self._context, q)

    def X_BT(self, q_arm) -> RigidTransform:
        """TCP pose in the base frame."""
        self._set(q_arm)
        return self._tcp.CalcPoseInWorld(self._context)

    def jacobian(self, q_arm) -> np.ndarray:
        """6×7 spatial-velocity Jacobian [ω; v] of the TCP in B w.r.t. the arm joint rates."""
        self._set(q_arm)
        J = self._plant.CalcJacobianSpatialVelocity(
            self._context,
            JacobianWrtVariable.kV,
            self._tcp,
            np.zeros(3),
            self._plant.world_frame(),
            self._plant.world_frame(),
        )
        return J[:, self._v_index]


def tcp_state(kinematics: TcpKinematics, q_arm) -> np.ndarray:
    """[x, y, z, yaw] of the TCP in the base frame."""
    X = kinematics.X_BT(q_arm)
    return np.concatenate([X.translation(), [tcp_yaw(X.rotation())]])


class DiffIK:
    """Moves joint set-points toward a TCP target [x, y, z, yaw] in B, one small step at a time."""

    def __init__(
        self,
        kinematics: TcpKinematics,
        *,
        gain_per_s: float = 12.0,
        max_linear_speed_mps: float = 0.35,
        max_angular_speed_radps: float = 1.5,
        damping: float = 0.05,
        joint_margin_rad: float = 0.02,
    ):
        self.kinematics = kinematics
        self.gain = gain_per_s
        self.max_v = max_linear_speed_mps
        self.max_w = max_angular_speed_radps
        self.damping = damping
        self.margin = joint_margin_rad

    def step(self, q_arm, target_BT, dt: float) -> np.ndarray:
        """One integration step of length ``dt`` from ``q_arm`` toward ``target_BT``."""
        X_BT = self.kinematics.X_BT(q_arm)
        R_target = tcp_rotation(target_BT[3])
        v = self.gain * (np.asarray(target_BT[:3]) - X_BT.translation())
        angle_axis = (R_target @ X_BT.rotation().inverse()).ToAngleAxis()
        w = self.gain * angle_axis.angle() * angle_axis.axis()
        v *= min(1.0, self.max_v / max(np.linalg.norm(v), 1e-12))
        w *= min(1.0, self.max_w / max(np.linalg.norm(w), 1e-12))
        dq = dls_step(self.kinematics.jacobian(q_arm), np.concatenate([w, v]), self.damping) * dt
        dq = np.clip(dq, -self.kinematics.v_max * dt, self.kinematics.v_max * dt)
        return np.clip(
            q_arm + dq,
            self.kinematics.q_lower + self.margin,
            self.kinematics.q_upper - self.margin,
        )


def apply_action(tcp_BT: np.ndarray, action: np.ndarray) -> np.ndarray:
    """Target [x, y, z, yaw] = measured TCP state + the action's (dx, dy, dz, dyaw)."""
    target = np.asarray(tcp_BT, dtype=float) + np.asarray(action[:4], dtype=float)
    target[3] = float(wrap_angle(target[3]))
    return target
