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

The arm's kinematics, IK and collision spheres are :mod:`n2m_drake.predictors.panda_kinematics`
(Pinocchio; ``ik_backend: pinocchio`` picks its per-candidate Pinocchio IK loop instead of
the vectorized one, the same answers ~5× slower).
"""

from __future__ import annotations

import time

import numpy as np
from scipy.spatial import cKDTree as KDTree

from n2m_drake.perception.cloud import PointCloudXYZRGB
from n2m_drake.perception.occupancy import Footprint, FootprintChecker, OccupancyGrid
from n2m_drake.predictors.base import Observation, PosePrediction
from n2m_drake.predictors.config import Reachability
from n2m_drake.predictors.panda_kinematics import TCP_FRAME, PandaArm, tcp_rotations
from n2m_drake.predictors.reach_targets import ReachTargets, reach_targets, sample_region_facing
from n2m_drake.tasks.regions import REACHABILITY

# The base's collision box in B (mobile_base.sdf), checked against the arm below the mount.
BASE_BOX_B = (np.array([-0.52, -0.25, 0.02]), np.array([0.11, 0.25, 0.40]))
# Points below this height are floor (as for the occupancy grid); the floor itself is z = 0.
FLOOR_BAND_M = 0.05
# Clearance beyond this earns no more score in mode ``best``.
CLEARANCE_CAP_M = 0.05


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
