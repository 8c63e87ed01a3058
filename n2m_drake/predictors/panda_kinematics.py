"""The Panda arm's kinematics and collision spheres for the reachability baseline (Pinocchio).

Kinematics come from Pinocchio (``buildModelFromUrdf`` + ``buildGeomFromUrdf`` with the
package dir ``models/``; fingers locked open, ``panda_link0`` on the base at z = 0.40 m).
`PandaArm.solve_ik` runs damped-least-squares iterations vectorized in numpy over all
candidates on the joint placements Pinocchio parsed (a per-candidate loop of Pinocchio
calls, `solve_ik_pinocchio`, gives the same answers but is ~5× slower: 166 vs 33 ms for 256
targets); Pinocchio's own FK (`tcp_pose_pinocchio`) re-verifies a chosen solution.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from n2m_drake.control.ik import TCP_FRAME
from n2m_drake.models import MODELS_DIR
from n2m_drake.scenario import ArmConfig

PANDA_URDF = MODELS_DIR / "panda" / "panda_arm_hand.urdf"
HOME_Q = np.array(ArmConfig().home_q)
# models/robot/mobile_base.sdf: frame arm_mount, where the station welds panda_link0.
ARM_MOUNT_Z_M = 0.40
FINGER_JOINTS = ("panda_finger_joint1", "panda_finger_joint2")
# Link groups in chain order; the fingers count as the hand.
_GROUPS = [f"panda_link{i}" for i in range(8)] + ["panda_hand"]
JOINT_MARGIN_RAD = 0.02


def tcp_rotations(yaw: np.ndarray) -> np.ndarray:
    """(…, 3, 3) R_BT of top-down TCPs: Rz(yaw) · diag(1, −1, −1) (diff_ik.tcp_rotation)."""
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.zeros((*np.shape(yaw), 3, 3))
    R[..., 0, 0], R[..., 0, 1], R[..., 1, 0], R[..., 1, 1], R[..., 2, 2] = c, s, s, -c, -1.0
    return R


def rotation_log(R: np.ndarray) -> np.ndarray:
    """(N, 3) rotation vectors of (N, 3, 3) rotations (accurate away from angle π)."""
    v = 0.5 * np.stack(
        [R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], 1
    )
    sin = np.linalg.norm(v, axis=1)
    cos = np.clip((np.trace(R, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    angle = np.arctan2(sin, cos)
    return v * np.where(sin > 1e-12, angle / np.maximum(sin, 1e-12), 1.0)[:, None]


class PandaArm:
    """The Panda's Pinocchio model (fingers locked open) and batched kinematics in the base
    frame B, plus collision spheres derived from the URDF's collision primitives."""

    def __init__(self, urdf=PANDA_URDF, home_q=HOME_Q, finger_width_m: float = 0.08):
        full = pin.buildModelFromUrdf(str(urdf))
        geom = pin.buildGeomFromUrdf(
            full, str(urdf), pin.GeometryType.COLLISION, package_dirs=[str(MODELS_DIR)]
        )
        q_ref = pin.neutral(full)
        lock = [full.getJointId(name) for name in FINGER_JOINTS]
        for jid in lock:
            q_ref[full.joints[jid].idx_q] = 0.5 * finger_width_m
        self.model, self.geom = pin.buildReducedModel(full, geom, lock, q_ref)
        self.data = self.model.createData()
        m = self.model
        if m.nq != 7 or any(m.joints[i].shortname() != "JointModelRZ" for i in range(1, 8)):
            raise RuntimeError(f"{urdf}: expected 7 revolute-z arm joints")
        self.q_lower = m.lowerPositionLimit.copy()
        self.q_upper = m.upperPositionLimit.copy()
        self.home_q = np.asarray(home_q, dtype=np.float64)
        self.tcp_id = m.getFrameId(TCP_FRAME)
        tcp = m.frames[self.tcp_id]
        if tcp.parentJoint != 7:
            raise RuntimeError(f"{TCP_FRAME} is not on joint 7")
        self._M = np.stack([m.jointPlacements[i].homogeneous for i in range(1, 8)])
        self._M_tcp = tcp.placement.homogeneous
        # Joint 7's origin in the TCP frame (for the reach test).
        self.p_TJ7 = -self._M_tcp[:3, :3].T @ self._M_tcp[:3, 3]
        self.X_B0 = np.eye(4)
        self.X_B0[2, 3] = ARM_MOUNT_Z_M
        self._spheres_from_geometry()
        T, T_tcp = self.fk(self.home_q[None])
        self.home_tcp_B = T_tcp[0, :3, 3].copy()
        self.home_yaw_B = float(np.arctan2(T_tcp[0, 1, 0], T_tcp[0, 0, 0]))
        self.shoulder_B = T[0, 2, :3, 3].copy()
        self.home_all_B = self.sphere_centres(T, with_groups=True)[0]
        self._self_pairs(T)
        self.reach_m = self._reach_radius()

    # -- geometry -----------------------------------------------------------------------

    def _spheres_from_geometry(self) -> None:
        joints, centres, radii, groups, coarse = [], [], [], [], []
        for obj in self.geom.geometryObjects:
            shape, P = obj.geometry, obj.placement
            link = obj.name.rsplit("_", 1)[0]
            group = _GROUPS.index("panda_hand" if "finger" in link else link)
            if isinstance(shape, pin.coal.Sphere):
                c, r = [P.translation], shape.radius
            elif isinstance(shape, pin.coal.Cylinder):
                # A chain of spheres spaced r/2 covers the cylinder (and its capsule) to
                # within 3 % of r at the scallops.
                r, h = shape.radius, shape.halfLength
                n = int(np.ceil(2 * h / (0.5 * r))) + 1
                c = P.translation + np.linspace(-h, h, n)[:, None] * P.rotation[:, 2]
            elif isinstance(shape, pin.coal.Box):
                c, r = [P.translation], float(np.linalg.norm(shape.halfSide))
            else:
                raise RuntimeError(f"{obj.name}: unsupported collision shape {type(shape)}")
            c = np.atleast_2d(c)
            joints += [obj.parentJoint] * len(c)
            centres.append(c)
            radii += [r] * len(c)
            groups += [group] * len(c)
            coarse += [not isinstance(shape, pin.coal.Cylinder)] * len(c)
        self.sphere_joint = np.array(joints)
        self.sphere_centre_J = np.concatenate(centres)
        self.sphere_radius = np.array(radii)
        self.sphere_group = np.array(groups)
        # Links 0 and 1 sit on the base top by construction.
        self.base_check = self.sphere_group >= 2
        # Per link, a bounding sphere (all its spheres share one joint frame): the cloud
        # check skips the link's spheres when the bound is clear.
        G = len(_GROUPS)
        self.group_joint = np.array([joints[groups.index(g)] for g in range(G)])
        self.group_centre_J = np.array(
            [self.sphere_centre_J[self.sphere_group == g].mean(axis=0) for g in range(G)]
        )
        self.group_radius = np.array(
            [
                np.max(
                    np.linalg.norm(self.sphere_centre_J[m] - self.group_centre_J[g], axis=1)
                    + self.sphere_radius[m]
                )
                for g in range(G)
                for m in [self.sphere_group == g]
            ]
        )
        self._all_joint = np.concatenate([self.sphere_joint, self.group_joint])
        self._all_centre_J = np.concatenate([self.sphere_centre_J, self.group_centre_J])
        self._coarse = np.flatnonzero(coarse)

    def _self_pairs(self, T_home: np.ndarray) -> None:
        """Pairs of the URDF's own spheres (the coarse set) on links ≥ 3 apart that are
        apart at home; indices into the sphere arrays."""
        k = self._coarse
        c = self.sphere_centres(T_home)[0][k]
        g, r = self.sphere_group[k], self.sphere_radius[k]
        i, j = np.triu_indices(len(k), 1)
        apart = np.linalg.norm(c[i] - c[j], axis=1) > r[i] + r[j] + 0.01
        keep = (np.abs(g[i] - g[j]) >= 3) & apart
        self.self_pairs = (k[i[keep]], k[j[keep]])

    def _reach_radius(self, num: int = 20000) -> float:
        """Largest shoulder-to-joint-7 distance over random configurations (+2 cm)."""
        rng = np.random.default_rng(0)
        q = rng.uniform(self.q_lower, self.q_upper, (num, 7))
        T, _ = self.fk(q)
        return float(np.linalg.norm(T[:, 7, :3, 3] - self.shoulder_B, axis=1).max() + 0.02)

    # -- batched kinematics -------------------------------------------------------------

    def fk(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Joint frames in B (N, 8, 4, 4) — index 0 is panda_link0, i the frame of joint i —
        and the TCP pose (N, 4, 4), for configurations q (N, 7)."""
        q = np.asarray(q, dtype=np.float64)
        N = len(q)
        frames = np.empty((N, 8, 4, 4))
        frames[:, 0] = self.X_B0
        Rz = np.zeros((N, 4, 4))
        Rz[:, 2, 2] = Rz[:, 3, 3] = 1.0
        c, s = np.cos(q), np.sin(q)
        T = frames[:, 0]
        for i in range(7):
            Rz[:, 0, 0], Rz[:, 0, 1], Rz[:, 1, 0], Rz[:, 1, 1] = c[:, i], -s[:, i], s[:, i], c[:, i]
            T = (T @ self._M[i]) @ Rz
            frames[:, i + 1] = T
        return frames, T @ self._M_tcp

    @staticmethod
    def jacobian(frames: np.ndarray, T_tcp: np.ndarray) -> np.ndarray:
        """(N, 6, 7) [v; ω] Jacobian of the TCP point in B."""
        z = frames[:, 1:, :3, 2]
        r = T_tcp[:, None, :3, 3] - frames[:, 1:, :3, 3]
        return np.concatenate([np.cross(z, r), z], axis=2).transpose(0, 2, 1)

    def sphere_centres(self, frames: np.ndarray, with_groups: bool = False) -> np.ndarray:
        """(N, S, 3) collision-sphere centres in B (then the G link-bound centres if
        ``with_groups``)."""
        joint, c = (
            (self._all_joint, self._all_centre_J)
            if with_groups
            else (self.sphere_joint, self.sphere_centre_J)
        )
        T = frames[:, joint]
        return (T[..., :3, :3] @ c[:, :, None])[..., 0] + T[..., :3, 3]

    def manipulability(self, q: np.ndarray) -> np.ndarray:
        frames, T_tcp = self.fk(q)
        J = self.jacobian(frames, T_tcp)
        return np.sqrt(np.maximum(np.linalg.det(J @ J.transpose(0, 2, 1)), 0.0))

    # -- IK -----------------------------------------------------------------------------

    def solve_ik(self, q0, p_BT, R_BT, iterations=40, tol_p=0.002, tol_r=0.02, damping=0.05):
        """Damped least squares from q0 (N, 7) toward TCP poses (N, 3), (N, 3, 3), all
        candidates at once. Returns (q (N, 7), converged (N,))."""
        q = np.array(q0, dtype=np.float64)
        done = np.zeros(len(q), dtype=bool)
        lo, hi = self.q_lower + JOINT_MARGIN_RAD, self.q_upper - JOINT_MARGIN_RAD
        eye = damping**2 * np.eye(6)
        for _ in range(iterations + 1):
            idx = np.flatnonzero(~done)
            if idx.size == 0:
                break
            frames, T_tcp = self.fk(q[idx])
            e_p = p_BT[idx] - T_tcp[:, :3, 3]
            e_r = rotation_log(R_BT[idx] @ T_tcp[:, :3, :3].transpose(0, 2, 1))
            ok = (np.linalg.norm(e_p, axis=1) < tol_p) & (np.linalg.norm(e_r, axis=1) < tol_r)
            done[idx[ok]] = True
            idx, frames, T_tcp = idx[~ok], frames[~ok], T_tcp[~ok]
            if idx.size == 0 or _ == iterations:
                break
            err = np.concatenate([e_p[~ok], e_r[~ok]], axis=1)
            # Steps of at most 10 cm / 0.5 rad keep the linearization honest far away.
            scale = np.minimum(1.0, 0.1 / np.maximum(np.linalg.norm(err[:, :3], axis=1), 1e-12))
            scale = np.minimum(scale, 0.5 / np.maximum(np.linalg.norm(err[:, 3:], axis=1), 1e-12))
            J = self.jacobian(frames, T_tcp)
            y = np.linalg.solve(J @ J.transpose(0, 2, 1) + eye, (err * scale[:, None])[..., None])
            q[idx] = np.clip(q[idx] + (J.transpose(0, 2, 1) @ y)[..., 0], lo, hi)
        return q, done

    def solve_ik_pinocchio(self, q0, p_BT, R_BT, iterations=40, tol_p=0.002, tol_r=0.02,
                           damping=0.05):  # fmt: skip
        """The same DLS, one candidate at a time with Pinocchio's FK, frame Jacobian and SE(3)
        log (its CLIK example): the reference the batched solver is tested against."""
        model, data, fid = self.model, self.data, self.tcp_id
        lo, hi = self.q_lower + JOINT_MARGIN_RAD, self.q_upper - JOINT_MARGIN_RAD
        q_out, ok = np.array(q0, dtype=np.float64), np.zeros(len(q0), dtype=bool)
        for n in range(len(q_out)):
            oMdes = pin.SE3(R_BT[n], p_BT[n] - self.X_B0[:3, 3])
            q = q_out[n].copy()
            for it in range(iterations + 1):
                pin.forwardKinematics(model, data, q)
                oMf = pin.updateFramePlacement(model, data, fid)
                e_p = oMdes.translation - oMf.translation
                e_r = pin.log3(oMdes.rotation @ oMf.rotation.T)
                if np.linalg.norm(e_p) < tol_p and np.linalg.norm(e_r) < tol_r:
                    ok[n] = True
                    break
                if it == iterations:
                    break
                J = pin.computeFrameJacobian(model, data, q, fid, pin.LOCAL_WORLD_ALIGNED)
                err = np.concatenate([e_p, e_r])
                err *= min(1.0, 0.1 / max(np.linalg.norm(e_p), 1e-12))
                err *= min(1.0, 0.5 / max(np.linalg.norm(err[3:]), 1e-12))
                dq = J.T @ np.linalg.solve(J @ J.T + damping**2 * np.eye(6), err)
                q = np.clip(q + dq, lo, hi)
            q_out[n] = q
        return q_out, ok

    def tcp_pose_pinocchio(self, q: np.ndarray) -> np.ndarray:
        """X_BT (4, 4) from Pinocchio's own forward kinematics."""
        pin.framesForwardKinematics(self.model, self.data, np.asarray(q, dtype=np.float64))
        return self.X_B0 @ self.data.oMf[self.tcp_id].homogeneous
