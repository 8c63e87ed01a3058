"""The reachability and Mobi-π baselines on every task's scene (not only pick), and the
close_door reach targets against the close_door expert's own arc."""

import numpy as np
import pytest

from n2m_drake.policies.demos import DemoWriter, Episode
from n2m_drake.predictors import Observation, make_predictor
from n2m_drake.predictors.config import MobiPi, Reachability
from n2m_drake.predictors.mobipi import make_station_renderer
from n2m_drake.predictors.reach_targets import (
    estimate_door_normal,
    in_region_facing,
    reach_targets,
)
from n2m_drake.tasks import close_door, make_task, task_names
from n2m_drake.tasks.regions import offset_pose

KEYFRAMES = {
    "pick": ("pre_grasp", "grasp"),
    "drop": ("release",),
    "close_drawer": ("approach", "push"),
    "close_door": ("over", "descend", "sweep_start", "sweep_middle", "sweep_end"),
}


@pytest.fixture(scope="module", params=task_names())
def scene(request):
    """The task's scene (seed 1, reset), the head camera's cloud from a navigation end pose
    off the reference, and the observation the predictors get there."""
    from n2m_drake.policies.rollout import build_rollout

    task = make_task(request.param)
    station, _, diagram = build_rollout(task, task.make_expert(None), 1)
    context = diagram.CreateDefaultContext()
    task.reset(station, context, np.random.default_rng(1))
    reference = task.reference_poses(station, context)[0]
    nav = offset_pose(reference, -0.3, 0.2, 0.2)
    station.set_base_pose(context, nav)
    p_target = task.target_position(station, context)
    obs = Observation(station.capture_cloud(context), nav, p_WTarget=p_target)
    return request.param, station, context, obs


def test_reachability_finds_a_pose_the_drake_cross_check_accepts(scene):
    task, station, context, obs = scene
    predictor = make_predictor(
        Reachability(num_samples=128, cross_check=True), task=task, station=station, context=context
    )
    prediction = predictor.predict(obs)
    assert prediction.X_WB is not None and prediction.collision_free
    targets = reach_targets(task, obs.p_WTarget, obs.cloud, obs.X_WB)
    assert in_region_facing(prediction.X_WB, obs.p_WTarget, targets.approach_W, 0.55)[0]
    check = prediction.diagnostics["cross_checks"][-1]
    assert check["ok"]
    assert tuple(t["name"] for t in check["targets"]) == KEYFRAMES[task]


def test_mobipi_searches_the_task_area_of_every_task(scene, tmp_path):
    task, station, context, obs = scene
    rng = np.random.default_rng(0)
    writer = DemoWriter(tmp_path / "demos", task)
    for i in range(2):
        images = rng.integers(0, 255, (2, 96, 96, 3), dtype=np.uint8)
        zeros = np.zeros((2, 6), np.float32)
        writer.add(i, Episode(images, zeros, zeros[:, :5], np.zeros(3), i, True))
    config = MobiPi(num_initial=4, num_iterations=4, batch_size=4, demos=str(writer.root))
    predictor = make_predictor(config, task=task, renderer=make_station_renderer(station, context))
    prediction = predictor.predict(obs)
    d = prediction.diagnostics
    assert d["num_evaluations"] == 8 and d["num_scored"] >= 1
    assert prediction.X_WB is not None and prediction.collision_free
    assert np.linalg.norm(prediction.X_WB[:2] - obs.p_WTarget[:2]) <= 2.5


def test_close_door_targets_follow_the_experts_sweep():
    """From the cloud, the door's face and the expert's own push targets (door_push_target,
    ground truth) are recovered: the sweep's start at the true opening to 1.5 cm, its end
    (past closed; the unknown opening turns the carcass frame a little) to 4 cm."""
    from n2m_drake.policies.rollout import build_rollout

    task = make_task("close_door")
    station, _, diagram = build_rollout(task, task.make_expert(None), 2)
    context = diagram.CreateDefaultContext()
    task.reset(station, context, np.random.default_rng(2))
    plant = station.plant
    plant_context = plant.GetMyContextFromRoot(context)
    carcass, door = task._bodies(station)
    X_WC = plant.EvalBodyPoseInWorld(plant_context, carcass)
    X_WD = plant.EvalBodyPoseInWorld(plant_context, door)
    angle = close_door.door_angle(X_WC, X_WD)
    truth = {"R_BC": X_WC.rotation().matrix(), "p_BH": X_WD.translation()}
    nav = offset_pose(task.reference_poses(station, context)[0], -0.3, 0.2, 0.2)
    station.set_base_pose(context, nav)
    cloud = station.capture_cloud(context)
    p_handle = task.target_position(station, context)

    normal = estimate_door_normal(cloud, p_handle)
    assert normal is not None
    assert np.degrees(np.arccos(normal @ X_WD.rotation().matrix()[:, 0])) < 3.0
    targets = {t.name: t for t in reach_targets("close_door", p_handle, cloud, nav).targets}
    start = close_door.door_push_target(truth, angle - close_door.SWEEP_LEAD_RAD, 0.0)
    end = close_door.door_push_target(truth, close_door.SWEEP_END_RAD, 0.0)
    assert np.linalg.norm(targets["sweep_start"].p_WT - start[:3]) < 0.015
    assert np.linalg.norm(targets["sweep_end"].p_WT - end[:3]) < 0.04
    # The closed door's face is where the sweep ends, not a straight push from the handle.
    assert np.linalg.norm(targets["sweep_end"].p_WT[:2] - p_handle[:2]) > 0.3
    assert targets["over"].p_WT[2] == pytest.approx(close_door.OVER_DOOR_TCP_Z_M)
