"""The OMPL base planner and its time parameterization, on hand-made occupancy grids."""

import numpy as np
import pytest

from n2m_drake.perception.occupancy import OccupancyGrid
from n2m_drake.planning import (
    PLANNER_ALGORITHMS,
    BasePlanner,
    BasePlannerConfig,
    Limits,
    time_parameterize,
)
from n2m_drake.planning.ompl_planner import motion_samples

R = 0.02
DOOR_HALF_M = 0.5
LIMITS = Limits(max_speed_mps=0.6, max_yaw_rate_radps=1.2, max_accel_mps2=0.5,
                max_yaw_accel_radps2=1.5)  # fmt: skip


def room_with_door(enclose_goal: bool = False) -> OccupancyGrid:
    """A 6 × 4 m walled room split at x = 0 by a wall with a 1 m doorway at |y| < 0.5; with
    `enclose_goal`, a closed 1.6 m box of walls around (1.5, 0)."""
    occ = np.zeros((300, 200), bool)
    occ[[0, -1], :] = True
    occ[:, [0, -1]] = True
    y = -2.0 + (np.arange(200) + 0.5) * R
    occ[148:152, np.abs(y) > DOOR_HALF_M] = True
    if enclose_goal:
        occ[185:265, [60, 140]] = True
        occ[[185, 265], 60:141] = True
    return OccupancyGrid(occ, np.array([-150, -100]), R)


@pytest.mark.parametrize("drive", ["holonomic", "differential"])
def test_path_through_the_doorway(drive):
    planner = BasePlanner(BasePlannerConfig(drive=drive))
    grid = room_with_door()
    start, goal = np.array([-2.0, 1.2, 0.5]), np.array([2.0, -1.2, 3.0])
    result = planner.plan(grid, start, goal)
    assert result.success and result.reason is None
    np.testing.assert_allclose(result.path[0], start)
    np.testing.assert_allclose(result.path[-1], goal)
    checker = planner.checker(grid)
    assert planner.path_is_free(checker, result.path)
    # The executed motions cross the wall only through the doorway.
    radius = checker.footprint.max_radius_m()
    legs = zip(result.path[:-1], result.path[1:], strict=True)
    samples = np.concatenate([motion_samples(a, b, drive, 0.005, radius) for a, b in legs])
    at_wall = samples[np.abs(samples[:, 0]) < 0.02]
    assert len(at_wall) and np.all(np.abs(at_wall[:, 1]) < DOOR_HALF_M)
    assert result.plan_time_s < 1.0


def test_enclosed_goal_fails_cleanly_with_a_reason():
    planner = BasePlanner(BasePlannerConfig(timeout_s=0.2))
    grid = room_with_door(enclose_goal=True)
    result = planner.plan(grid, [-2.0, 0.0, 0.0], [1.5, 0.0, 0.0])
    assert not result.success and result.reason == "no_path" and len(result.path) == 0
    # Start or goal in collision: an outcome, found before any search.
    assert planner.plan(grid, [0.0, 1.5, 0.0], [1.5, 0.0, 0.0]).reason == "start_in_collision"
    assert planner.plan(grid, [-2.0, 0.0, 0.0], [0.0, -1.5, 0.0]).reason == "goal_in_collision"


@pytest.mark.parametrize("algorithm", PLANNER_ALGORITHMS)
def test_every_algorithm_plans(algorithm):
    # FMT / BFMT expand a fixed batch of 1000 samples first (~0.4-1 s here, several seconds
    # on a loaded machine); the others return as soon as they have a path, or refine (the
    # asymptotically optimal ones) until the timeout.
    timeout_s = 15.0 if "FMT" in algorithm else 0.3
    planner = BasePlanner(BasePlannerConfig(algorithm=algorithm, timeout_s=timeout_s))
    result = planner.plan(room_with_door(), [-2.0, 1.0, 0.0], [-1.0, -1.0, 1.0])
    assert result.success, result.status
    assert result.algorithm == algorithm


def test_config_errors_name_the_field():
    with pytest.raises(ValueError, match="planner.algorithm"):
        BasePlanner(BasePlannerConfig(algorithm="LazyPRM"))
    with pytest.raises(ValueError, match="planner.drive"):
        BasePlanner(BasePlannerConfig(drive="ackermann"))


def _finite_differences(traj, dt=1e-3):
    t = np.arange(0.0, traj.duration_s + dt, dt)
    q = traj.value(t)
    v = np.diff(q, axis=0) / dt
    a = np.diff(v, axis=0) / dt
    return t, q, v, a


@pytest.mark.parametrize("drive", ["holonomic", "differential"])
def test_time_parameterization_respects_the_limits(drive):
    path = np.array([[0.0, 0.0, 0.0], [1.5, 0.4, 1.0], [1.6, 0.4, -2.5], [3.0, -1.0, 3.0]])
    traj = time_parameterize(path, LIMITS, drive)
    t, q, v, a = _finite_differences(traj)
    np.testing.assert_allclose(q[0], path[0])
    np.testing.assert_allclose(q[-1, :2], path[-1, :2], atol=1e-9)
    assert abs(np.remainder(q[-1, 2] - path[-1, 2] + np.pi, 2 * np.pi) - np.pi) < 1e-9
    tol = 1.01
    assert np.hypot(v[:, 0], v[:, 1]).max() <= LIMITS.max_speed_mps * tol
    assert np.abs(v[:, 2]).max() <= LIMITS.max_yaw_rate_radps * tol
    assert np.hypot(a[:, 0], a[:, 1]).max() <= LIMITS.max_accel_mps2 * tol
    assert np.abs(a[:, 2]).max() <= LIMITS.max_yaw_accel_radps2 * tol
    # At rest at both ends, and the analytic rate agrees with the finite differences.
    np.testing.assert_allclose(traj.rate(0.0), 0.0, atol=1e-12)
    np.testing.assert_allclose(traj.rate(traj.duration_s), 0.0, atol=1e-9)
    np.testing.assert_allclose(traj.rate(t[1:-1:50]), v[1::50], atol=2e-3)
    # Each waypoint is passed through (every motion ends at rest on it).
    for p in path[1:-1]:
        assert np.min(np.hypot(*(q[:, :2] - p[:2]).T)) < 1e-6
    if drive == "differential":
        # Turn-drive-turn: whenever the base translates, it moves along its heading.
        moving = np.hypot(v[:, 0], v[:, 1]) > 1e-3
        heading = np.arctan2(v[moving, 1], v[moving, 0])
        err = np.remainder(heading - q[:-1][moving, 2] + np.pi, 2 * np.pi) - np.pi
        assert np.abs(err).max() < 1e-3
        assert not np.any(moving & (np.abs(v[:, 2]) > 1e-6))


def test_trajectory_of_one_pose_stands_still():
    traj = time_parameterize(np.array([[0.5, 0.5, 0.2]]), LIMITS)
    assert traj.duration_s == 0.0
    np.testing.assert_allclose(traj.value(3.0), [0.5, 0.5, 0.2])


def test_plans_are_seeded_per_query_not_per_process():
    grid = room_with_door()
    query = ([-2.0, 1.2, 0.5], [2.0, -1.2, 3.0])
    first = BasePlanner(BasePlannerConfig(simplify=False), stream=3)
    other = BasePlanner(BasePlannerConfig(simplify=False), stream=4)
    paths = [first.plan(grid, *query).path]
    for _ in range(3):
        other.plan(grid, *query)  # OMPL's generator moves on meanwhile
    paths.append(BasePlanner(BasePlannerConfig(simplify=False), stream=3).plan(grid, *query).path)
    np.testing.assert_array_equal(paths[0], paths[1])
