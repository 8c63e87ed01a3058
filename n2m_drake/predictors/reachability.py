"""The IK + collision reachability baseline (Pinocchio), batched over candidate base poses.

A candidate base pose (x, y, θ) in the reachability region is feasible when

1. its footprint is free in the 2 cm occupancy grid of the observed cloud;
2. every task TCP target (:mod:`n2m_drake.predictors.reach_targets`), expressed in the
   candidate's base frame, passes a reach-distance test (the wrist point of a top-down TCP
   lies within the arm's reach of the shoulder) and is reached by damped-least-squares IK
   from the home configuration (then warm-started target to target) within joint limits;
3. the arm at home and at every target configuration is collision-free: its collision
   spheres (the URDF's spheres, cylinders as sphere chains, finger pads as spheres) are at
   least ``collision_margin_m`` from every cloud point above the 5 cm floor band (a
   single-threaded scipy KD-tree: pykdtree's OpenMP threads stall on a shared 2-core
   machine, 24 ms instead of 1 ms per query batch), from the floor and the base box
   (analytic), and the URDF's own spheres on links ≥ 3 apart (and apart at home) from
   each other.

The scene is the **point cloud** — what the robot senses, the same input every predictor
gets — not the simulator's geometry: unseen obstacles are free, as for a real robot; the
Drake cross-check (``cross_check: true``) then verifies the choice against the true scene.
Points of the object the hand is meant to touch are excluded (``ReachTargets.exclusions``).

Kinematics come from Pinocchio (``buildModelFromUrdf`` + ``buildGeomFromUrdf`` with the
package dir ``models/``; fingers locked open, ``panda_link0`` on the base at z = 0.40 m).
The default IK backend runs the iterations vectorized in numpy over all candidates on the
joint placements Pinocchio parsed (a per-candidate loop of Pinocchio calls, ``ik_backend:
pinocchio``, gives the same answers but is ~5× slower: 166 vs 33 ms for 256 targets);
Pinocchio's own FK re-verifies the chosen solution.
"""

from __future__ import annotations

import time

import numpy as np
import pinocchio as pin
from scipy.spatial import cKDTree as KDTree

from n2m_drake.models import MODELS_DIR
from n2m_drake.perception.cloud import PointCloudXYZRGB
from n2m_drake.perception.occupancy import Footprint, FootprintChecker, OccupancyGrid
from n2m_drake.predictors.base import Observation, PosePrediction
from n2m_drake.predictors.config import Reachability
from n2m_drake.predictors.reach_targets import ReachTargets, reach_targets, sample_region_facing
from n2m_drake.scenario import ArmConfig
from n2m_drake.tasks.regions import REACHABILITY

PANDA_URDF = MODELS_DIR / "panda" / "panda_arm_hand.urdf"
HOME_Q = np.array(ArmConfig().home_q)
# models/robot/mobile_base.sdf: frame arm_mount, where the station welds panda_link0.
ARM_MOUNT_Z_M = 0.40
# The base's collision box in B (mobile_base.sdf), checked against the arm below the mount.
BASE_BOX_B = (np.array([-0.52, -0.25, 0.02]), np.array([0.11, 0.25, 0.40]))
FINGER_JOINTS = ("panda_finger_joint1", "panda_finger_joint2")
TCP_FRAME = "panda_hand_tcp"
# Link groups in chain order; the fingers count as the hand.
_GROUPS = [f"panda_link{i}" for i in range(8)] + ["panda_hand"]
JOINT_MARGIN_RAD = 0.02
# Points below this height are floor (as for the occupancy grid); the floor itself is z = 0.
FLOOR_BAND_M = 0.05
# Clearance beyond this earns no more score in mode ``best``.
CLEARANCE_CAP_M = 0.05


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


class CloudCollision:
    """Sphere-vs-point clearance over a KD-tree of the scene points (world frame)."""

    def __init__(self, xyz_W: np.ndarray):
        self.num_points = len(xyz_W)
        self._tree = KDTree(np.ascontiguousarray(xyz_W, dtype=np.float32)) if len(xyz_W) else None

    def _nearest(self, points: np.ndarray, bound: float) -> np.ndarray:
        d, _ = self._tree.query(points, distance_upper_bound=bound)
        return np.where(np.isfinite(d), d, np.inf)

    def clearance(self, centres_W, radii, cap_m: float = CLEARANCE_CAP_M, groups=None):
        """(B, S) distance from each sphere's surface (centres (B, S, 3)) to the nearest point,
        capped at ``cap_m``. With ``groups = (group of each sphere (S,), bound centres
        (B, G, 3), bound radii (G,))`` only spheres of links whose bounding sphere comes
        within ``cap_m`` of a point are queried (the rest are ≥ cap_m clear)."""
        B, S = centres_W.shape[:2]
        out = np.full((B, S), cap_m)
        if self._tree is None:
            return out
        query = np.ones((B, S), dtype=bool)
        if groups is not None:
            group, g_centres, g_radii = groups
            d = self._nearest(g_centres.reshape(-1, 3), float(g_radii.max() + cap_m))
            query = (d.reshape(B, -1) - g_radii < cap_m)[:, group]
        if query.any():
            r = np.broadcast_to(radii, (B, S))[query]
            d = self._nearest(centres_W[query], float(r.max() + cap_m))
            out[query] = np.minimum(d - r, cap_m)
        return out


def _to_world(p_B: np.ndarray, X_WB: np.ndarray) -> np.ndarray:
    """Points (N, …, 3) in each base frame → world."""
    c, s = np.cos(X_WB[:, 2]), np.sin(X_WB[:, 2])
    extra = (slice(None),) + (None,) * (p_B.ndim - 2)
    x = X_WB[:, 0][extra] + c[extra] * p_B[..., 0] - s[extra] * p_B[..., 1]
    y = X_WB[:, 1][extra] + s[extra] * p_B[..., 0] + c[extra] * p_B[..., 1]
    return np.stack([x, y, p_B[..., 2]], axis=-1)


def _box_distance(p: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Signed distance of points to an axis-aligned box (negative inside)."""
    outside = np.linalg.norm(np.maximum(np.maximum(lo - p, p - hi), 0.0), axis=-1)
    inside = np.minimum(p - lo, hi - p).min(axis=-1)
    return np.where(inside > 0, -inside, outside)


class ReachabilityPredictor:
    """Samples base poses and keeps those from which the arm reaches the task's TCP targets
    collision-free (module docstring); picks one at random (``random``) or the best scored.

    ``task`` names the task (its TCP targets); ``station`` and ``context`` (the station and
    a root context of the scene the observation came from) are needed for ``cross_check``.
    """

    name = "reachability"

    def __init__(self, config: Reachability | None = None, *, task: str = "pick",
                 station=None, context=None, arm: PandaArm | None = None):  # fmt: skip
        self.config = config or Reachability()
        c = self.config
        if c.mode not in ("random", "best"):
            raise ValueError(f"Reachability.mode: {c.mode!r} is not 'random' or 'best'")
        if c.ik_backend not in ("batched", "pinocchio"):
            raise ValueError(f"Reachability.ik_backend: {c.ik_backend!r} is not batched/pinocchio")
        if c.num_samples < 1:
            raise ValueError(f"Reachability.num_samples must be >= 1, got {c.num_samples}")
        if c.cross_check and (station is None or context is None):
            raise ValueError(
                "Reachability.cross_check needs the station and context of the observed "
                "scene: make_predictor(config, task=..., station=..., context=...)"
            )
        self.task = task
        self.station, self.context = station, context
        self.arm = arm or PandaArm()

    def evaluate(self, poses: np.ndarray, xyz_W: np.ndarray, targets: ReachTargets) -> dict:
        """Feasibility of candidate poses (N, 3) against scene points ``xyz_W`` (M, 3) above
        the floor band: per-candidate arrays — the cumulative stage masks
        (``footprint_free`` ⊇ ``in_reach`` ⊇ ``ik_reached`` ⊇ ``feasible``), ``q``
        (N, K, 7), ``manipulability``, ``clearance_m`` — and the stage timings."""
        c, arm = self.config, self.arm
        timing, t = {}, time.perf_counter()
        N, K = len(poses), len(targets.targets)
        lo = poses[:, :2].min(axis=0) - Footprint().max_radius_m() - 0.1
        hi = poses[:, :2].max(axis=0) + Footprint().max_radius_m() + 0.1
        phantom = targets.exclusion_mask(xyz_W, footprint=True)
        grid = OccupancyGrid.from_cloud(xyz_W[~phantom], bounds=(lo, hi), min_height_m=0.0)
        free = FootprintChecker(grid, Footprint()).are_free(poses)
        timing["footprint_s"] = time.perf_counter() - t

        t = time.perf_counter()
        p_BT, yaw_BT = targets.in_base_frame(poses, arm.home_yaw_B)
        R_BT = tcp_rotations(yaw_BT)
        # Reach test: joint 7's origin (fixed relative to the TCP) within reach of the shoulder.
        wrist = p_BT + R_BT @ arm.p_TJ7
        in_reach = free & np.all(np.linalg.norm(wrist - arm.shoulder_B, axis=2) <= arm.reach_m, 1)
        candidates = np.flatnonzero(in_reach)
        q = np.full((N, K, 7), np.nan)
        reached = np.zeros(N, dtype=bool)
        if candidates.size:
            solve = arm.solve_ik if c.ik_backend == "batched" else arm.solve_ik_pinocchio
            q_prev = np.broadcast_to(arm.home_q, (candidates.size, 7))
            ok = np.ones(candidates.size, dtype=bool)
            for k in range(K):
                q_k, ok_k = solve(
                    q_prev, p_BT[candidates, k], R_BT[candidates, k], c.ik_iterations,
                    c.position_tolerance_m, c.angle_tolerance_rad,
                )  # fmt: skip
                q[candidates, k] = q_k
                ok &= ok_k
                q_prev = q_k
            reached[candidates[ok]] = True
        timing["ik_s"] = time.perf_counter() - t

        t = time.perf_counter()
        idx = np.flatnonzero(reached)
        clearance = np.full(N, -np.inf)
        feasible = np.zeros(N, dtype=bool)
        num_points = 0
        if idx.size:
            r = arm.sphere_radius
            margin = c.collision_margin_m
            frames, _ = arm.fk(q[idx].reshape(-1, 7))
            all_B = arm.sphere_centres(frames, with_groups=True).reshape(idx.size, K, -1, 3)
            centres_B = all_B[:, :, : len(r)]
            # Itself (targets only: home is known clear), the base box, the floor.
            i, j = arm.self_pairs
            gap2 = np.sum((centres_B[:, :, i] - centres_B[:, :, j]) ** 2, axis=-1)
            ok = np.all(gap2 >= (r[i] + r[j]) ** 2, axis=(1, 2))
            d_base = _box_distance(centres_B[:, :, arm.base_check], *BASE_BOX_B)
            ok &= np.all(d_base - r[arm.base_check] >= margin, axis=(1, 2))
            ok &= np.all(centres_B[..., 2] - r >= margin, axis=(1, 2))
            # The scene points, at home and at every target.
            idx = idx[ok]
            if idx.size:
                home_B = np.broadcast_to(arm.home_all_B, (idx.size, 1, *arm.home_all_B.shape))
                all_W = _to_world(np.concatenate([home_B, all_B[ok]], axis=1), poses[idx])
                all_W = all_W.reshape(idx.size * (K + 1), -1, 3)
                centres_W, bounds_W = all_W[:, : len(r)], all_W[:, len(r) :]
                cap = CLEARANCE_CAP_M
                box_lo = centres_W.reshape(-1, 3).min(axis=0) - r.max() - cap
                box_hi = centres_W.reshape(-1, 3).max(axis=0) + r.max() + cap
                near = np.all((xyz_W >= box_lo) & (xyz_W <= box_hi), axis=1)
                points = xyz_W[near]
                points = points[~targets.exclusion_mask(points)]
                num_points = len(points)
                groups = (arm.sphere_group, bounds_W, arm.group_radius)
                d = CloudCollision(points).clearance(centres_W, r, cap, groups)
                d = d.reshape(idx.size, -1).min(axis=1)
                clearance[idx] = d
                feasible[idx] = d >= margin
        timing["collision_s"] = time.perf_counter() - t
        manip = np.zeros(N)
        if feasible.any():
            manip[feasible] = arm.manipulability(q[feasible].reshape(-1, 7)).reshape(-1, K).min(1)
        return {
            "feasible": feasible,
            "footprint_free": free,
            "in_reach": in_reach,
            "ik_reached": reached,
            "q": q,
            "manipulability": manip,
            "clearance_m": clearance,
            "p_BT": p_BT,
            "yaw_BT": yaw_BT,
            "timing": timing,
            "num_scene_points": num_points,
        }

    def scene_points(self, observation: Observation) -> np.ndarray:
        """The cloud points a candidate's footprint or arm could touch: within the region's
        radius + the arm's reach of the target, above the floor band (``FLOOR_BAND_M``; the
        floor itself is checked analytically) and below the arm's top."""
        xyz = observation.cloud.xyz
        p = np.asarray(observation.p_WTarget, dtype=np.float32)
        half = REACHABILITY.radius_m + self.arm.reach_m + 0.4
        keep = (np.abs(xyz[:, 0] - p[0]) <= half) & (np.abs(xyz[:, 1] - p[1]) <= half)
        keep &= (xyz[:, 2] >= FLOOR_BAND_M) & (xyz[:, 2] <= self.arm.shoulder_B[2] + 1.2)
        return xyz[keep]

    def predict(self, observation: Observation) -> PosePrediction:
        t0 = time.perf_counter()
        c = self.config
        if observation.p_WTarget is None:
            raise ValueError("ReachabilityPredictor needs the target_hint input")
        rng = np.random.default_rng(c.seed)
        xyz = self.scene_points(observation)
        sensed = PointCloudXYZRGB(xyz, np.zeros((len(xyz), 3), np.uint8))
        targets = reach_targets(
            self.task, observation.p_WTarget, sensed, observation.X_WB, self.arm.home_tcp_B
        )
        p_T = np.asarray(observation.p_WTarget, dtype=np.float64)
        poses = sample_region_facing(
            rng, c.num_samples, p_T, targets.approach_W, targets.standoff_m
        )
        result = self.evaluate(poses, xyz, targets)
        feasible = np.flatnonzero(result["feasible"])
        if c.mode == "random":
            order = rng.permutation(feasible)
        else:
            m = result["manipulability"][feasible]
            cl = np.clip(result["clearance_m"][feasible], 0.0, CLEARANCE_CAP_M) / CLEARANCE_CAP_M
            score = m / max(m.max(initial=0.0), 1e-12) + c.clearance_weight * cl
            order = feasible[np.argsort(-score, kind="stable")]
        chosen, checks = (int(order[0]) if order.size else None), []
        t_check = time.perf_counter()
        if c.cross_check and order.size:
            chosen = None
            for i in order[: c.max_cross_checks]:
                check = drake_cross_check(
                    self.station, self.context, poses[i], result["p_BT"][i], result["yaw_BT"][i],
                    result["q"][i], targets, self.arm, c,
                )  # fmt: skip
                checks.append(check)
                if check["ok"]:
                    chosen = int(i)
                    break
        cross_check_s = time.perf_counter() - t_check
        diagnostics = {
            "task": self.task,
            "mode": c.mode,
            "targets": list(targets.names),
            "num_samples": len(poses),
            "fraction_feasible": float(result["feasible"].mean()),
            "num_feasible": int(feasible.size),
            "stage_counts": {
                k: int(result[k].sum())
                for k in ("footprint_free", "in_reach", "ik_reached", "feasible")
            },
            **result["timing"],
            "num_scene_points": result["num_scene_points"],
            "candidates": poses,
            "feasible_mask": result["feasible"],
        }
        if chosen is not None:
            q_chosen = result["q"][chosen]
            diagnostics.update(
                q_arm=q_chosen.tolist(),
                manipulability=float(result["manipulability"][chosen]),
                clearance_m=float(result["clearance_m"][chosen]),
                pinocchio_tcp_error_m=float(
                    max(
                        np.linalg.norm(
                            self.arm.tcp_pose_pinocchio(qk)[:3, 3] - result["p_BT"][chosen, k]
                        )
                        for k, qk in enumerate(q_chosen)
                    )
                ),
            )
        if c.cross_check:
            diagnostics.update(cross_checks=checks, cross_check_s=cross_check_s)
        return PosePrediction(
            poses[chosen].copy() if chosen is not None else None,
            chosen is not None,
            candidates_tried=len(poses),
            time_s=time.perf_counter() - t0,
            diagnostics=diagnostics,
        )


def drake_cross_check(station, context, X_WB, p_BT, yaw_BT, q_arm, targets: ReachTargets,
                      arm: PandaArm, config: Reachability) -> dict:  # fmt: skip
    """Verifies a chosen pose on the station's plant with the true scene geometry.

    On a scratch copy of ``context`` with the base at ``X_WB`` and the arm at home it checks
    (a) the robot's minimum signed distance to the scene at home, (b) per TCP target, Drake's
    ``InverseKinematics`` (joint limits, the TCP pose within the IK tolerances, and
    ``AddMinimumDistanceLowerBoundConstraint``) seeded from home and, if that fails, from the
    Pinocchio solution, and (c) the Pinocchio solution's own TCP error and minimum distance in
    Drake's geometry. Only robot-vs-scene pairs count: pairs within the robot and within the
    scene (e.g. the box on the table) are filtered, and so are the hand and fingers vs the
    object they are meant to touch (the whole arm vs an object it sweeps away,
    ``targets.object_swept``).
    """
    from pydrake.geometry import CollisionFilterDeclaration
    from pydrake.math import RigidTransform, RotationMatrix
    from pydrake.multibody.inverse_kinematics import InverseKinematics
    from pydrake.multibody.tree import BodyIndex
    from pydrake.solvers import Solve

    plant, sg = station.plant, station.scene_graph
    scratch = context.Clone()
    pc = plant.GetMyMutableContextFromRoot(scratch)
    plant.SetPositions(pc, station.base_instance, np.asarray(X_WB, dtype=float))
    arm_joints = [
        plant.GetJointByName(f"panda_joint{i}", station.arm_instance) for i in range(1, 8)
    ]
    dofs = np.array([j.position_start() for j in arm_joints])
    q_all = plant.GetPositions(pc)
    q_all[dofs] = arm.home_q
    plant.SetPositions(pc, q_all)
    robot = [plant.get_body(b) for inst in (station.base_instance, station.arm_instance)
             for b in plant.GetBodyIndices(inst)]  # fmt: skip
    robot_ids = {int(b.index()) for b in robot}
    scene = [plant.get_body(BodyIndex(i)) for i in range(plant.num_bodies()) if i not in robot_ids]
    hand = [plant.GetBodyByName(n, station.arm_instance)
            for n in ("panda_hand", "panda_leftfinger", "panda_rightfinger")]  # fmt: skip
    objects = [b for b in scene if b.name() in targets.object_bodies]
    declaration = (
        CollisionFilterDeclaration()
        .ExcludeWithin(plant.CollectRegisteredGeometries(robot))
        .ExcludeWithin(plant.CollectRegisteredGeometries(scene))
    )
    if objects:
        touching = [b for b in robot if b.model_instance() == station.arm_instance]
        declaration.ExcludeBetween(
            plant.CollectRegisteredGeometries(touching if targets.object_swept else hand),
            plant.CollectRegisteredGeometries(objects),
        )
    sg.collision_filter_manager(sg.GetMyMutableContextFromRoot(scratch)).Apply(declaration)

    arm_ids = {
        g for b in plant.GetBodyIndices(station.arm_instance)
        for g in plant.GetCollisionGeometriesForBody(plant.get_body(b))
    }  # fmt: skip

    def min_distance(arm_only: bool = False) -> float:
        """Smallest robot-vs-scene signed distance (only the arm's, if arm_only), ≤ 0.2 m."""
        query = plant.get_geometry_query_input_port().Eval(pc)
        pairs = query.ComputeSignedDistancePairwiseClosestPoints(max_distance=0.2)
        if arm_only:
            pairs = [p for p in pairs if p.id_A in arm_ids or p.id_B in arm_ids]
        return float(min((p.distance for p in pairs), default=0.2))

    tcp = plant.GetFrameByName(TCP_FRAME, station.arm_instance)
    c, s = np.cos(X_WB[2]), np.sin(X_WB[2])
    R_WB = RotationMatrix.MakeZRotation(float(X_WB[2]))
    fixed = np.setdiff1d(np.arange(plant.num_positions()), dofs)
    q_home_all = q_all.copy()
    out = {
        "X_WB": [float(v) for v in X_WB],
        "home_min_distance_m": min_distance(),
        "home_arm_min_distance_m": min_distance(arm_only=True),
        "targets": [],
    }
    for k, name in enumerate(targets.names):
        p_W = np.array([X_WB[0] + c * p_BT[k, 0] - s * p_BT[k, 1],
                        X_WB[1] + s * p_BT[k, 0] + c * p_BT[k, 1], p_BT[k, 2]])  # fmt: skip
        X_WT = RigidTransform(R_WB @ RotationMatrix(tcp_rotations(yaw_BT[k])), p_W)
        # (c) the Pinocchio solution in Drake's kinematics and geometry.
        q_pin = q_home_all.copy()
        q_pin[dofs] = q_arm[k]
        plant.SetPositions(pc, q_pin)
        err = float(np.linalg.norm(tcp.CalcPoseInWorld(pc).translation() - p_W))
        entry = {
            "name": name,
            "pinocchio_tcp_error_m": err,
            "pinocchio_arm_min_distance_m": min_distance(arm_only=True),
        }
        # (b) Drake's IK.
        ik = InverseKinematics(plant, pc, with_joint_limits=True)
        prog, qv = ik.get_mutable_prog(), ik.q()
        prog.AddBoundingBoxConstraint(q_home_all[fixed], q_home_all[fixed], qv[fixed])
        tol = np.full(3, config.position_tolerance_m)
        ik.AddPositionConstraint(tcp, [0, 0, 0], plant.world_frame(), p_W - tol, p_W + tol)
        ik.AddOrientationConstraint(
            tcp, RotationMatrix(), plant.world_frame(), X_WT.rotation(), config.angle_tolerance_rad
        )
        ik.AddMinimumDistanceLowerBoundConstraint(config.cross_check_min_distance_m, 0.01)
        prog.AddQuadraticErrorCost(np.eye(7), arm.home_q, qv[dofs])
        entry["drake_ik_ok"] = False
        for seed_name, seed in (("home", q_home_all), ("pinocchio", q_pin)):
            result = Solve(prog, seed)
            if result.is_success():
                entry.update(drake_ik_ok=True, drake_ik_seed=seed_name,
                             drake_q_arm=result.GetSolution(qv)[dofs].tolist())  # fmt: skip
                break
        out["targets"].append(entry)
    plant.SetPositions(pc, q_home_all)
    out["ok"] = bool(
        out["home_min_distance_m"] >= config.cross_check_min_distance_m
        and all(e["drake_ik_ok"] for e in out["targets"])
    )
    return out
