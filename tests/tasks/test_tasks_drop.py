"""Drop: the box starts held, success predicate on hand-set states, expert rollouts."""

import itertools

import numpy as np
import pytest
from pydrake.math import RigidTransform, RollPitchYaw
from pydrake.multibody.math import SpatialVelocity
from pydrake.systems.analysis import Simulator

from n2m_drake.perception.cloud import PointCloudXYZRGB
from n2m_drake.policies.rollout import (
    RESET_STREAM,
    StartPose,
    build_rollout,
    place_robot,
    rollout,
    start_in_collision,
)
from n2m_drake.tasks import make_task
from n2m_drake.tasks.drop import OPENING_FRAME, REFERENCE_P_BN, TCP_FRAME
from n2m_drake.tasks.pick import BOX_BODY
from n2m_drake.tasks.regions import offset_pose


class _Wait:
    """Keeps the arm still with the gripper closed."""

    uses_image = False

    def reset(self):
        pass

    def act(self, obs):
        return np.array([0, 0, 0, 0, 1], np.float32)


@pytest.fixture(scope="module")
def drop_setup():
    task = make_task("drop")
    station, _, diagram = build_rollout(task, _Wait(), seed=4)
    return task, station, diagram


def _set_box(station, context, X_WO):
    plant = station.plant
    plant.SetFreeBodyPose(station.plant_context(context), plant.GetBodyByName(BOX_BODY), X_WO)


def _opening(station, context):
    return station.plant.GetFrameByName(OPENING_FRAME).CalcPoseInWorld(
        station.plant_context(context)
    )


def _box_in_tcp(station, context):
    plant, plant_context = station.plant, station.plant_context(context)
    X_WT = plant.GetFrameByName(TCP_FRAME).CalcPoseInWorld(plant_context)
    return X_WT.inverse() @ plant.EvalBodyPoseInWorld(plant_context, plant.GetBodyByName(BOX_BODY))


def test_box_starts_in_the_closed_gripper_and_stays_while_the_arm_waits(drop_setup):
    task, station, diagram = drop_setup
    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    (pose,) = task.reference_poses(station, context)
    station.set_base_pose(context, pose)
    task.reset(station, context, np.random.default_rng([4, RESET_STREAM]))
    X_TO_start = _box_in_tcp(station, context)
    monitor = task.make_monitor(station, context)
    simulator.AdvanceTo(1.5)
    X_TO = _box_in_tcp(station, context)
    assert np.linalg.norm(X_TO.translation() - X_TO_start.translation()) < 0.005
    # The box's thin x axis lies along the fingers' closing axis (the TCP's y axis).
    assert abs(X_TO.rotation().matrix()[1, 0]) > 0.99
    assert not monitor.task_status(context).done
    width = station.diagram.GetOutputPort("gripper.position_measured").Eval(
        station.diagram.GetMyContextFromRoot(context)
    )[0]
    assert 0.035 < width < 0.05  # squeezing the 5 cm box


def test_box_resting_inside_the_bin_is_success(drop_setup):
    task, station, diagram = drop_setup
    context = diagram.CreateDefaultContext()
    monitor = task.make_monitor(station, context)
    X_WN = _opening(station, context)
    # Lying on the bin's floor (1.5 cm thick, rim at 0.40 m), turned and off centre.
    p = X_WN @ np.array([0.06, -0.08, -0.40 + 0.015 + 0.025])
    _set_box(station, context, RigidTransform(RollPitchYaw(0, np.pi / 2, 0.4), p))
    status = monitor.task_status(context)
    assert status.done and status.success


def test_box_moving_inside_the_bin_is_not_yet_success(drop_setup):
    task, station, diagram = drop_setup
    context = diagram.CreateDefaultContext()
    monitor = task.make_monitor(station, context)
    p = _opening(station, context) @ np.array([0.0, 0.0, -0.2])
    _set_box(station, context, RigidTransform(p))
    body = station.plant.GetBodyByName(BOX_BODY)
    station.plant.SetFreeBodySpatialVelocity(
        station.plant_context(context), body, SpatialVelocity([0, 0, 0], [0, 0, -1.0])
    )
    assert not monitor.task_status(context).done


@pytest.mark.parametrize("p_N", [[0.3, 0.0, -0.35], [0.0, -0.5, -0.35], [0.21, 0.1, -0.2]], ids=str)
def test_box_below_the_rim_outside_the_bin_is_a_drop(drop_setup, p_N):
    task, station, diagram = drop_setup
    context = diagram.CreateDefaultContext()
    monitor = task.make_monitor(station, context)
    _set_box(station, context, RigidTransform(_opening(station, context) @ np.array(p_N)))
    status = monitor.task_status(context)
    assert status.done and not status.success and status.reason == "object_dropped"


def test_box_above_the_bin_is_not_done(drop_setup):
    task, station, diagram = drop_setup
    context = diagram.CreateDefaultContext()
    monitor = task.make_monitor(station, context)
    _set_box(station, context, RigidTransform(_opening(station, context) @ np.array([0, 0, 0.1])))
    assert not monitor.task_status(context).done


def test_reference_pose_stands_beside_the_bin_not_in_front(drop_setup):
    task, station, diagram = drop_setup
    context = diagram.CreateDefaultContext()
    (X_WRef,) = task.reference_poses(station, context)
    c, s = np.cos(X_WRef[2]), np.sin(X_WRef[2])
    p_BN = np.array([[c, s], [-s, c]]) @ (task.target_position(station, context)[:2] - X_WRef[:2])
    np.testing.assert_allclose(p_BN, REFERENCE_P_BN, atol=1e-9)
    # The bin is well off the heading: "stand in front, facing it" is not this pose.
    assert np.degrees(np.arctan2(p_BN[1], p_BN[0])) > 25.0


def test_every_demo_start_is_clear_of_the_bin(drop_setup):
    """The corners of the demo spread (depth, lateral, yaw) are free in the simulator's
    geometry, in a scene with the bin turned and moved (seed 4)."""
    task, station, diagram = drop_setup
    context = diagram.CreateDefaultContext()
    (X_WRef,) = task.reference_poses(station, context)
    depth, lateral, yaw_deg = task.demo_spread
    for dx, dy, dyaw in itertools.product((-depth, depth), (-lateral, lateral), (-1, 1)):
        pose = offset_pose(X_WRef, dx, dy, np.radians(dyaw * yaw_deg))
        place_robot(task, station, context, pose, seed=4)
        assert start_in_collision(station, context) is None, (dx, dy, dyaw)


@pytest.mark.parametrize("seed", [3, 8])
def test_expert_drops_the_box_into_the_bin(seed):
    task = make_task("drop")
    outcome = rollout(task, task.make_expert(None), StartPose(), seed=seed)
    assert outcome.success, outcome.reason


def test_start_inside_the_bin_is_reported():
    task = make_task("drop")
    outcome = rollout(task, task.make_expert(None), StartPose(offset=(0.45, 0.0, 0.0)), seed=2)
    assert not outcome.success
    assert outcome.reason.startswith("start_in_collision")


def test_in_pick_drop_layout_the_box_starts_in_the_gripper_too():
    # pick_drop parents the box's free joint to the table top: the reset must still put it
    # between the fingers (in world), not at the hand's world pose taken relative to the table.
    task = make_task("drop")
    station, _, diagram = build_rollout(task, _Wait(), seed=4, layout="pick_drop")
    context = diagram.CreateDefaultContext()
    assert station.plant.HasModelInstanceNamed("table")
    (pose,) = task.reference_poses(station, context)
    place_robot(task, station, context, pose, 4)
    X_TO = _box_in_tcp(station, context)
    assert np.linalg.norm(X_TO.translation()) < 0.05
    assert start_in_collision(station, context) is None


def _points_near(cloud, p_W, radius_m):
    return int((np.linalg.norm(cloud.xyz - np.asarray(p_W), axis=1) < radius_m).sum())


def test_the_box_in_the_hand_is_masked_from_head_camera_clouds_like_the_robot():
    """In the hand, the box is part of the robot for perception: gone from the on-demand
    capture, from the diagram's point_cloud port and from the stitched S (whose re-rendered
    views would otherwise show a box in front of every capture pose); the same box lying on
    the pick table, away from the hand, stays in the cloud."""
    task = make_task("drop")
    station, _, diagram = build_rollout(task, _Wait(), seed=4, layout="pick_drop")
    context = diagram.CreateDefaultContext()
    (pose,) = task.reference_poses(station, context)
    place_robot(task, station, context, pose, 4)
    plant, plant_context = station.plant, station.plant_context(context)
    box = plant.GetBodyByName(BOX_BODY)
    p_WBox = plant.EvalBodyPoseInWorld(plant_context, box).translation()
    box_labels = station.masked_labels(context)
    assert len(box_labels) > len(station.point_cloud_system.masked_labels())
    assert _points_near(station.capture_cloud(context), p_WBox, 0.08) == 0
    port = station.diagram.GetOutputPort("head_camera.point_cloud")
    cloud = PointCloudXYZRGB.from_drake(port.Eval(station.diagram.GetMyContextFromRoot(context)))
    assert _points_near(cloud, p_WBox, 0.08) == 0
    assert _points_near(station.capture_stitched_cloud(context), p_WBox, 0.08) == 0
    # The camera sees the box there: without the mask, its points are in the cloud.
    depth = station.camera.depth_image_32F_output_port()
    sensor_context = station.camera.GetMyContextFromRoot(context)
    unmasked = station.point_cloud_system.cloud_from_images(
        depth.Eval(sensor_context),
        station.camera.color_image_output_port().Eval(sensor_context),
        station.camera.label_image_output_port().Eval(sensor_context),
        station.camera.body_pose_in_world_output_port().Eval(sensor_context),
        masked_labels=station.point_cloud_system.masked_labels(),  # the robot's only
    )
    assert _points_near(unmasked, p_WBox, 0.08) > 20

    # On the table, in view of the camera: not held, not masked.
    X_WTable = plant.GetFrameByName("top_center").CalcPoseInWorld(plant_context)
    X_WBox = X_WTable @ RigidTransform([0.0, 0.0, 0.05])
    station.set_free_body_pose_in_world(context, BOX_BODY, X_WBox)
    np.testing.assert_array_equal(
        station.masked_labels(context), station.point_cloud_system.masked_labels()
    )
