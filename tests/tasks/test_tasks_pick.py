"""Pick task: success predicate on hand-set states, reference pose, expert rollouts."""

import numpy as np
import pytest
from pydrake.math import RigidTransform, RollPitchYaw

from n2m_drake.control.base import wrap_angle
from n2m_drake.policies.rollout import StartPose, build_rollout, rollout
from n2m_drake.tasks import make_task
from n2m_drake.tasks.pick import (
    BOX_BODY,
    REFERENCE_P_BO,
    REFERENCE_YAW_FROM_TABLE_DEG,
    grasp_yaw,
)


@pytest.fixture(scope="module")
def pick_setup():
    task = make_task("pick")
    station, _, diagram = build_rollout(task, task.make_expert(None), seed=5)
    return task, station, diagram


def _set_box(station, context, p_W):
    X_WB = RigidTransform(RollPitchYaw(0, 0, 0.3), p_W)
    station.set_free_body_pose_in_world(context, BOX_BODY, X_WB)
    X_WB_now = station.plant.EvalBodyPoseInWorld(
        station.plant_context(context), station.plant.GetBodyByName(BOX_BODY)
    )
    np.testing.assert_allclose(X_WB_now.GetAsMatrix4(), X_WB.GetAsMatrix4(), atol=1e-12)


def test_success_needs_lift_held_for_one_second(pick_setup):
    task, station, diagram = pick_setup
    context = diagram.CreateDefaultContext()
    monitor = task.make_monitor(station, context)
    p0 = task.target_position(station, context)
    # On the table: not done.
    assert not monitor.task_status(context).done
    _set_box(station, context, p0 + [0, 0, 0.12])
    for t in np.arange(0.0, 0.95, 0.1):
        context.SetTime(t)
        assert not monitor.task_status(context).done, f"success too early at {t}"
    context.SetTime(1.0)
    status = monitor.task_status(context)
    assert status.done and status.success


def test_lift_below_threshold_is_not_success(pick_setup):
    task, station, diagram = pick_setup
    context = diagram.CreateDefaultContext()
    monitor = task.make_monitor(station, context)
    _set_box(station, context, task.target_position(station, context) + [0, 0, 0.08])
    for t in np.arange(0.0, 3.0, 0.1):
        context.SetTime(t)
        assert not monitor.task_status(context).done


def test_box_on_the_floor_is_a_drop(pick_setup):
    task, station, diagram = pick_setup
    context = diagram.CreateDefaultContext()
    monitor = task.make_monitor(station, context)
    _set_box(station, context, [0.3, 1.0, 0.05])
    status = monitor.task_status(context)
    assert status.done and not status.success and status.reason == "object_dropped"


def _set_fingers(station, context, width):
    plant = station.plant
    for name in ("panda_finger_joint1", "panda_finger_joint2"):
        plant.GetJointByName(name).set_translation(station.plant_context(context), 0.5 * width)


def test_gripper_shut_on_nothing_is_a_missed_grasp(pick_setup):
    task, station, diagram = pick_setup
    context = diagram.CreateDefaultContext()
    monitor = task.make_monitor(station, context)
    _set_fingers(station, context, 0.004)
    for t in np.arange(0.0, 0.45, 0.1):
        context.SetTime(t)
        assert not monitor.task_status(context).done
    context.SetTime(0.55)
    status = monitor.task_status(context)
    assert status.done and not status.success and status.reason == "grasp_missed"


def test_gripper_shut_on_the_box_or_open_is_not_a_miss(pick_setup):
    task, station, diagram = pick_setup
    for width in (0.05, 0.08):  # closed on the 5 cm box / open
        context = diagram.CreateDefaultContext()
        monitor = task.make_monitor(station, context)
        _set_fingers(station, context, width)
        for t in np.arange(0.0, 2.0, 0.1):
            context.SetTime(t)
            assert not monitor.task_status(context).done


def test_reference_pose_has_the_box_ahead_left_and_is_not_the_heuristic(pick_setup):
    task, station, diagram = pick_setup
    context = diagram.CreateDefaultContext()
    (X_WRef,) = task.reference_poses(station, context)
    p_box = task.target_position(station, context)
    c, s = np.cos(X_WRef[2]), np.sin(X_WRef[2])
    p_BO = np.array([[c, s], [-s, c]]) @ (p_box[:2] - X_WRef[:2])
    np.testing.assert_allclose(p_BO, REFERENCE_P_BO, atol=1e-9)
    # The box is well off the heading: "stand in front, facing it" is not this pose.
    assert np.degrees(np.arctan2(p_BO[1], p_BO[0])) > 15.0
    R_WT = (
        station.plant.GetFrameByName("top_center")
        .CalcPoseInWorld(station.plant.GetMyContextFromRoot(context))
        .rotation()
    )
    facing_table = np.arctan2(-R_WT.col(0)[1], -R_WT.col(0)[0])
    assert np.degrees(wrap_angle(X_WRef[2] - facing_table)) == pytest.approx(
        REFERENCE_YAW_FROM_TABLE_DEG, abs=1e-6
    )


def test_grasp_yaw_is_symmetric_and_nearest():
    R = RollPitchYaw(0, 0, np.pi / 2).ToRotationMatrix().matrix()
    assert grasp_yaw(R, 0.0) == pytest.approx(0.0, abs=1e-9)
    assert grasp_yaw(R, 3.0) == pytest.approx(np.pi, abs=1e-9)
    R = RollPitchYaw(0, 0, np.pi / 2 + 0.3).ToRotationMatrix().matrix()
    assert grasp_yaw(R, 0.0) == pytest.approx(0.3, abs=1e-9)


def test_expert_succeeds_from_reference_and_is_deterministic():
    task = make_task("pick")
    a = rollout(task, task.make_expert(None), StartPose(), seed=11)
    b = rollout(task, task.make_expert(None), StartPose(), seed=11)
    assert a.success, a.reason
    assert (a.success, a.reason, a.sim_time_s, a.policy_steps) == (
        b.success,
        b.reason,
        b.sim_time_s,
        b.policy_steps,
    )


def test_start_inside_the_table_is_reported():
    task = make_task("pick")
    # 0.3 m past the reference toward the box puts the base into the table.
    outcome = rollout(task, task.make_expert(None), StartPose(offset=(0.35, 0.0, 0.0)), seed=2)
    assert not outcome.success
    assert outcome.reason.startswith("start_in_collision")
