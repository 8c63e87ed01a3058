"""Navigation end poses are poses from which the head camera sees the target (simulator)."""

import numpy as np

from n2m_drake.policies.rollout import build_rollout, place_robot, task_area_poses
from n2m_drake.tasks import make_task
from n2m_drake.tasks.regions import TASK_AREA, sample_region, target_in_view

SEED = 3


def test_the_arm_hides_the_box_from_some_bearing_only_poses_and_none_are_drawn():
    task = make_task("pick")
    station, _, diagram = build_rollout(task, task.make_expert(None), SEED)
    context = diagram.CreateDefaultContext()
    X_WRef = task.reference_poses(station, context)[0]
    p_WBox = task.target_position(station, context)

    def seen_from(poses):
        reasons = []
        for X_WB in poses:
            place_robot(task, station, context, X_WB, SEED)
            reasons.append(station.target_visibility(context, p_WBox))
        return reasons

    # The bearing test alone (the box within ±50° of the heading) admits poses from which
    # the arm, at home in front of the head camera, hides the box.
    rng = np.random.default_rng(0)
    bearing_only = sample_region(
        TASK_AREA, X_WRef, rng, 24, p_WTarget=p_WBox, accept=target_in_view(p_WBox)
    )
    reasons = seen_from(bearing_only)
    assert reasons.count("occluded") >= 3 and reasons.count(None) >= 3
    # Navigation poses are drawn only where the camera sees it.
    drawn = task_area_poses(task, station, context, np.random.default_rng(1), 8, seed=SEED)
    assert seen_from(drawn) == [None] * 8


def test_the_target_tested_is_where_the_trials_task_state_puts_it():
    # close_door's handle moves with the door's seeded opening: a pose is judged by whether
    # the camera sees the handle of that door, not of the default one.
    task = make_task("close_door")
    seed = 1000000003
    station, _, diagram = build_rollout(task, task.make_expert(None), seed)
    context = diagram.CreateDefaultContext()
    default_handle = task.target_position(station, context)
    probe = context.Clone()
    place_robot(task, station, probe, task.reference_poses(station, context)[0], seed)
    handle = task.target_position(station, probe)
    assert np.linalg.norm(handle - default_handle) > 0.05  # the opening moved it
    drawn = task_area_poses(task, station, context, np.random.default_rng(2), 4, seed=seed)
    for X_WB in drawn:
        place_robot(task, station, probe, X_WB, seed)
        assert station.target_visibility(probe, handle) is None
