"""The planner's benchmark section: cross-room base queries in the pick_drop room.

The map is what the robot sees at the pick_drop start pose: the stitched head-camera cloud
(four captures while turning in place) projected to the 2 cm occupancy grid, so the table and
the bin (and the walls) are the obstacles. Queries go from the start side of the room
(x ≤ −1 m) to its far side (x ≥ 2.6 m, behind the table and the bin), seeded, each pose free.
"""

from __future__ import annotations

import time

import numpy as np

from n2m_drake.paths import DIAGRAMS_DIR
from n2m_drake.perception.occupancy import OccupancyGrid
from n2m_drake.planning.config import BasePlannerConfig
from n2m_drake.planning.ompl_planner import BasePlanner
from n2m_drake.scenario import load_scenario
from n2m_drake.station import build_station


def room_grid(seed: int = 0) -> tuple[OccupancyGrid, np.ndarray]:
    """(occupancy grid of the pick_drop room seen from its start pose, that start pose)."""
    scenario = load_scenario(filename=DIAGRAMS_DIR / "pick_drop.yaml")
    scenario.seed = seed
    scenario.head_camera.fps = 0.0
    station = build_station(scenario)
    context = station.diagram.CreateDefaultContext()
    cloud = station.capture_stitched_cloud(context)
    return OccupancyGrid.from_cloud(cloud), station.base_pose(context)


def cross_room_queries(planner: BasePlanner, grid, num: int, seed: int) -> np.ndarray:
    """(num, 2, 3) free (start, goal) pairs: start x ∈ [−3.2, −1], goal x ∈ [2.6, 3.4]."""
    checker = planner.checker(grid)
    rng = np.random.default_rng([seed, 11])
    pairs = []
    while len(pairs) < num:
        start = rng.uniform([-3.2, -3.2, -np.pi], [-1.0, 3.2, np.pi])
        goal = rng.uniform([2.6, -3.2, -np.pi], [3.4, 3.2, np.pi])
        if checker.is_free(*start) and checker.is_free(*goal):
            pairs.append((start, goal))
    return np.array(pairs)


def bench_planner(num_queries: int = 40, seed: int = 0) -> dict:
    """Median / 90th-percentile wall time (ms) of one cross-room query per drive mode (the
    footprint checker built once per map, as the sequencer does), its CPU time, the success
    count, waypoints after simplification, and the map's build costs."""
    t = time.perf_counter()
    grid, start = room_grid(seed)
    capture_s = time.perf_counter() - t
    out: dict = {"map_capture_s": capture_s, "grid_cells": int(np.prod(grid.shape))}
    for drive in ("holonomic", "differential"):
        planner = BasePlanner(BasePlannerConfig(drive=drive, seed=seed))
        t = time.perf_counter()
        checker = planner.checker(grid)
        checker_ms = 1e3 * (time.perf_counter() - t)
        queries = cross_room_queries(planner, grid, num_queries, seed)
        planner.plan(checker, *queries[0])  # warm-up
        wall, cpu, waypoints, ok = [], [], [], 0
        for q0, q1 in queries:
            c = time.process_time()
            result = planner.plan(checker, q0, q1)
            cpu.append(time.process_time() - c)
            wall.append(result.plan_time_s)
            ok += result.success
            if result.success:
                waypoints.append(len(result.path))
        prefix = "plan" if drive == "holonomic" else "plan_differential"
        out.update(
            {
                f"{prefix}_ms_median": 1e3 * float(np.median(wall)),
                f"{prefix}_ms_p90": 1e3 * float(np.percentile(wall, 90)),
                f"{prefix}_cpu_ms_median": 1e3 * float(np.median(cpu)),
                f"{prefix}_successes": ok,
                f"{prefix}_waypoints_mean": float(np.mean(waypoints)) if waypoints else 0.0,
                f"{prefix}_checker_build_ms": checker_ms,
            }
        )
    out.update({"queries": num_queries, "algorithm": BasePlannerConfig().algorithm})
    out["start_pose"] = [float(v) for v in start]
    return out
