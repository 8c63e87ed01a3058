"""OMPL SE(2) planning of the base footprint through an occupancy grid (design §7).

``BasePlanner(config).plan(grid, X_WB_start, X_WB_goal)`` returns a :class:`PlanResult`:
a simplified waypoint path, or the reason there is none (``start_in_collision``,
``goal_in_collision``, ``no_path``) — never an exception for an unplannable query.

A state (x, y, θ) is valid when the base's rectangle is free in the grid
(`perception.occupancy.FootprintChecker`: a per-yaw-bin lookup, ~µs per check). Motions are
checked explicitly:

- holonomic: OMPL's discrete motion validator, with the validity-checking resolution set
  from ``config.resolution_m`` (not OMPL's default 1 % of the space's extent);
- differential: a motion validator that checks the turn–drive–turn motion the base will
  execute (``planning.trajectory.turn_drive_turn``), sampled at the same resolution (turns
  by the arc of the footprint's farthest corner), all samples in one vectorized check.

OMPL's geometric planners (``config.algorithm``) and its PathSimplifier do the rest. The SE(2)
bounds are the grid's extent, grown to hold the start and the goal.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
from ompl import base as ob
from ompl import geometric as og
from ompl import util as ou

from n2m_drake.perception.occupancy import Footprint, FootprintChecker, OccupancyGrid
from n2m_drake.planning.config import BasePlannerConfig
from n2m_drake.planning.trajectory import turn_drive_turn

ou.setLogLevel(ou.LOG_WARN)


@dataclass
class PlanResult:
    """A planned base path or why there is none.

    Attributes:
        success: a collision-free path from start to goal was found.
        reason: None on success, else ``start_in_collision``, ``goal_in_collision`` or
            ``no_path`` (the planner's time ran out, or only an approximate path exists).
        path: (N, 3) waypoints [x, y, θ] (world, θ wrapped), start and goal included; empty
            on failure.
        plan_time_s: wall time of the whole query (checks, search, simplification).
        simplify_time_s: the simplification's share of it.
        raw_states: waypoints of the unsimplified solution.
        algorithm, drive: what planned it.
        status: OMPL's planner status string (empty when OMPL was not called).
    """

    success: bool
    reason: str | None
    path: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    plan_time_s: float = 0.0
    simplify_time_s: float = 0.0
    raw_states: int = 0
    algorithm: str = ""
    drive: str = ""
    status: str = ""

    def summary(self) -> dict:
        """JSON-ready numbers and strings (no arrays but the path)."""
        return {
            "success": self.success,
            "reason": self.reason,
            "path": np.round(self.path, 4).tolist(),
            "plan_ms": 1e3 * self.plan_time_s,
            "simplify_ms": 1e3 * self.simplify_time_s,
            "raw_states": self.raw_states,
            "algorithm": self.algorithm,
            "drive": self.drive,
            "status": self.status,
        }


def _seed_ompl(seed: int) -> None:
    """Reseeds OMPL's process-global generator (the planners and samplers a query creates draw
    their seeds from it). OMPL logs an error when its generator has already been used, but the
    reseed takes effect; the log is silenced for the call."""
    level = ou.getLogLevel()
    ou.setLogLevel(ou.LOG_NONE)
    try:
        ou.RNG.setSeed(int(seed))
    finally:
        ou.setLogLevel(level)


def motion_samples(q0, q1, drive: str, resolution_m: float, radius_m: float) -> np.ndarray:
    """(M, 3) poses along the motion q0 → q1 that the base executes — straight in (x, y, θ)
    (``holonomic``, θ the short way) or turn–drive–turn (``differential``) — spaced so that
    no point of a footprint of radius `radius_m` moves more than `resolution_m` between two
    of them (|Δxy| + radius·|Δθ| ≤ resolution). Both ends included."""
    x0, y0, t0 = (float(v) for v in q0)
    x1, y1, t1 = (float(v) for v in q1)
    if drive == "differential":
        waypoints = turn_drive_turn((x0, y0, t0), (x1, y1, t1))
    else:
        dt = math.remainder(t1 - t0, 2.0 * math.pi)
        waypoints = [np.array([x0, y0, t0]), np.array([x1, y1, t0 + dt])]
    out = [waypoints[0][None]]
    for a, b in zip(waypoints[:-1], waypoints[1:], strict=True):
        d = b - a
        extent = math.hypot(d[0], d[1]) + radius_m * abs(d[2])
        n = max(1, math.ceil(extent / resolution_m))
        out.append(a + (np.arange(1, n + 1) / n)[:, None] * d)
    return np.concatenate(out)


class MemoChecker:
    """A `FootprintChecker` with a memo of its answers per (yaw bin, grid cell).

    The checker's answer depends only on the cell that holds p_WB and on the yaw bin (its
    lookup covers every position in the cell and every yaw in the bin), so remembering it
    per (bin, cell) is exact. Motions of one map share most cells: later checks and later
    queries on the same map cost a lookup. Poses far outside the grid go to the checker.
    """

    def __init__(self, checker: FootprintChecker):
        self.checker = checker
        self.grid = checker.grid
        self.footprint = checker.footprint
        self._margin = int(checker.max_offset_cells) + 1
        nx, ny = checker.grid.shape
        shape = (checker.num_yaw_bins, nx + 2 * self._margin, ny + 2 * self._margin)
        self._memo = np.full(shape, -1, dtype=np.int8)
        self._origin = checker.grid.origin_cell - self._margin
        self._bin_rad = 2.0 * math.pi / checker.num_yaw_bins

    def _keys(self, poses: np.ndarray):
        r = self.grid.resolution_m
        i = np.floor(poses[:, 0] / r).astype(np.int64) - self._origin[0]
        j = np.floor(poses[:, 1] / r).astype(np.int64) - self._origin[1]
        b = np.rint(poses[:, 2] / self._bin_rad).astype(np.int64) % self._memo.shape[0]
        inside = (i >= 0) & (i < self._memo.shape[1]) & (j >= 0) & (j < self._memo.shape[2])
        return b, np.where(inside, i, 0), np.where(inside, j, 0), inside

    def are_free(self, poses: np.ndarray) -> np.ndarray:
        """(N,) bool, the same answers as `FootprintChecker.are_free`."""
        poses = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
        b, i, j, inside = self._keys(poses)
        known = self._memo[b, i, j]
        miss = (known < 0) | ~inside
        if miss.any():
            answers = self.checker.are_free(poses[miss])
            known = known.copy()
            known[miss] = answers
            keep = inside[miss]
            self._memo[b[miss][keep], i[miss][keep], j[miss][keep]] = answers[keep]
        return known.astype(bool)

    def is_free(self, x: float, y: float, theta: float) -> bool:
        return bool(self.are_free(np.array([[x, y, theta]]))[0])


class _MotionValidator(ob.MotionValidator):
    """Checks the motion s1 → s2 the base executes (see `motion_samples`), all its samples in
    one vectorized footprint check (one Python call per motion instead of one per state)."""

    def __init__(self, si, checker: MemoChecker, drive: str, resolution_m: float):
        super().__init__(si)
        self._checker = checker
        self._drive = drive
        self._resolution_m = resolution_m
        self._radius_m = checker.footprint.max_radius_m()

    def samples(self, q0, q1) -> np.ndarray:
        return motion_samples(q0, q1, self._drive, self._resolution_m, self._radius_m)

    def checkMotion(self, s1, s2, *_last_valid) -> bool:
        q0 = (s1.getX(), s1.getY(), s1.getYaw())
        q1 = (s2.getX(), s2.getY(), s2.getYaw())
        samples = self.samples(q0, q1)
        # Coarse first: most rejected motions hit an obstacle at one of every 8 samples.
        are_free = self._checker.are_free
        return bool(are_free(samples[::8]).all() and are_free(samples).all())


class BasePlanner:
    """Plans base paths with OMPL; one instance serves many queries (any grids)."""

    def __init__(
        self,
        config: BasePlannerConfig | None = None,
        footprint: Footprint | None = None,
        stream: int = 0,
    ):
        """`stream` (e.g. the trial seed) and `config.seed` seed the queries: the i-th query of
        a planner is seeded from (config.seed, stream, i), so a trial plans the same in any
        process, whatever was planned there before."""
        self.config = config if config is not None else BasePlannerConfig()
        problems = self.config.validate()
        if problems:
            raise ValueError("; ".join(f"planner.{k}: {v}" for k, v in problems))
        base = footprint if footprint is not None else Footprint()
        self.footprint = Footprint(
            base.x_min_m, base.x_max_m, base.y_min_m, base.y_max_m,
            base.inflation_m + self.config.inflation_m,
        )  # fmt: skip
        self._stream = int(stream)
        self.queries = 0

    def checker(self, grid: OccupancyGrid) -> MemoChecker:
        """The (memoized) footprint checker the planner validates states with on `grid`;
        pass it to `plan` to share its tables and memo across queries on one map."""
        return MemoChecker(FootprintChecker(grid, self.footprint))

    def plan(
        self,
        grid: OccupancyGrid | MemoChecker,
        X_WB_start,
        X_WB_goal,
        timeout_s: float | None = None,
    ) -> PlanResult:
        """A collision-free path X_WB_start → X_WB_goal ([x, y, θ] each) in `grid` (or a
        checker built by `checker`, to reuse its lookup tables across queries)."""
        t0 = time.perf_counter()
        cfg = self.config
        checker = grid if isinstance(grid, MemoChecker) else self.checker(grid)
        start = np.asarray(X_WB_start, dtype=float).reshape(3)
        goal = np.asarray(X_WB_goal, dtype=float).reshape(3)
        common = {"algorithm": cfg.algorithm, "drive": cfg.drive}
        for name, q in (("start", start), ("goal", goal)):
            if not checker.is_free(*q):
                return PlanResult(
                    False, f"{name}_in_collision", plan_time_s=time.perf_counter() - t0, **common
                )
        turn = abs(math.remainder(goal[2] - start[2], 2.0 * math.pi))
        if np.hypot(*(goal[:2] - start[:2])) < 1e-6 and turn < 1e-6:
            path = np.stack([start, goal])
            return PlanResult(True, None, path, time.perf_counter() - t0, raw_states=2, **common)
        query_seed = np.random.default_rng([self.config.seed, self._stream, self.queries])
        self.queries += 1
        _seed_ompl(int(query_seed.integers(1, 2**31)))
        path, raw, simplify_s, status = self._solve(checker, start, goal, timeout_s)
        elapsed = time.perf_counter() - t0
        if path is None:
            return PlanResult(False, "no_path", plan_time_s=elapsed, status=status, **common)
        return PlanResult(
            True,
            None,
            path=path,
            plan_time_s=elapsed,
            simplify_time_s=simplify_s,
            raw_states=raw,
            status=status,
            **common,
        )

    def _bounds(self, checker: FootprintChecker, start, goal) -> ob.RealVectorBounds:
        lo, hi = checker.grid.extent_xy_m
        margin = self.footprint.max_radius_m()
        lo = np.minimum(lo, np.minimum(start[:2], goal[:2]) - margin)
        hi = np.maximum(hi, np.maximum(start[:2], goal[:2]) + margin)
        bounds = ob.RealVectorBounds(2)
        for k in range(2):
            bounds.setLow(k, float(lo[k]))
            bounds.setHigh(k, float(hi[k]))
        return bounds

    def _solve(self, checker, start, goal, timeout_s):
        """(path or None, raw state count, simplification time, OMPL status string)."""
        cfg = self.config
        space = ob.SE2StateSpace()
        space.setBounds(self._bounds(checker, start, goal))
        ss = og.SimpleSetup(space)
        is_free = checker.is_free
        ss.setStateValidityChecker(lambda s: is_free(s.getX(), s.getY(), s.getYaw()))
        si = ss.getSpaceInformation()
        space.setup()
        # Explicit resolution (OMPL's default is 1 % of the extent); our motion validator
        # samples by `resolution_m` itself, this covers OMPL's own interpolations.
        si.setStateValidityCheckingResolution(min(1.0, cfg.resolution_m / space.getMaximumExtent()))
        validator = _MotionValidator(si, checker, cfg.drive, cfg.resolution_m)
        si.setMotionValidator(validator)
        states = []
        for q in (start, goal):
            s = space.allocState()
            s.setX(float(q[0]))
            s.setY(float(q[1]))
            s.setYaw(float(q[2]))
            states.append(s)
        ss.setStartAndGoalStates(states[0], states[1], cfg.goal_tolerance_m)
        ss.setPlanner(getattr(og, cfg.algorithm)(si))
        status = ss.solve(cfg.timeout_s if timeout_s is None else timeout_s)
        status_text = status.asString()
        if not ss.haveExactSolutionPath():
            return None, 0, 0.0, status_text
        solution = ss.getSolutionPath()
        raw = _path_array(solution)
        simplify_s = 0.0
        path = raw
        if cfg.simplify:
            t = time.perf_counter()
            # Vertex reduction and partial shortcuts: ~2 ms. B-spline smoothing adds ~100
            # vertices (each a rest-to-rest stop of the trajectory), the rope shortcut
            # shortens the room's paths by ~10 % for ~8 ms more. Re-checked motion by motion.
            simplifier = ss.getPathSimplifier()
            simplifier.reduceVertices(solution)
            simplifier.partialShortcutPath(solution)
            simplifier.reduceVertices(solution)
            simplified = _path_array(solution)
            if self.path_is_free(checker, simplified):
                path = simplified
            simplify_s = time.perf_counter() - t
        del solution
        path = path.copy()
        # Exactly the asked poses (OMPL may stop within the goal tolerance).
        path[0], path[-1] = start, goal
        return path, len(raw), simplify_s, status_text

    def path_is_free(self, checker: MemoChecker, path: np.ndarray) -> bool:
        """Every motion of `path` (as the base executes it) is free in `checker`."""
        radius = checker.footprint.max_radius_m()
        res, drive = self.config.resolution_m, self.config.drive
        samples = [
            motion_samples(a, b, drive, res, radius)
            for a, b in zip(path[:-1], path[1:], strict=True)
        ]
        return bool(len(path) == 1 or checker.are_free(np.concatenate(samples)).all())


def _path_array(path) -> np.ndarray:
    """(N, 3) [x, y, θ] of an OMPL PathGeometric (no OMPL object outlives the call)."""
    return np.array(
        [[s.getX(), s.getY(), s.getYaw()] for s in path.getStates()], dtype=float
    ).reshape(-1, 3)
