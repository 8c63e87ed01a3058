"""The IK + collision reachability baseline: kinematics, feasibility, the Drake cross-check."""

import numpy as np
import pytest
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import DiagramBuilder

from n2m_drake.perception.cloud import PointCloudXYZRGB
from n2m_drake.predictors import Observation, make_predictor
from n2m_drake.predictors.config import Reachability
from n2m_drake.predictors.panda_kinematics import PandaArm, tcp_rotations
from n2m_drake.predictors.reach_targets import in_region_facing, reach_targets, task_names
from n2m_drake.predictors.reachability import ReachabilityPredictor, _to_world, drake_cross_check
from n2m_drake.predictors.system import PredictorSystem
from n2m_drake.tasks.regions import offset_pose


@pytest.fixture(scope="module")
def arm():
    return PandaArm()


@pytest.fixture(scope="module")
def pick_scene():
    """The pick scene (seed 0), its cloud captured from a pose off the reference."""
    from n2m_drake.policies.rollout import build_rollout
    from n2m_drake.tasks import make_task

    task = make_task("pick")
    station, _, diagram = build_rollout(task, task.make_expert(None), 0)
    context = diagram.CreateDefaultContext()
    reference = task.reference_poses(station, context)[0]
    p_target = task.target_position(station, context)
    nav = offset_pose(reference, -0.3, 0.2, 0.2)
    station.set_base_pose(context, nav)
    cloud = station.capture_stitched_cloud(context)
    obs = Observation(cloud, nav, p_WTarget=p_target, X_WRef_cheat=reference[None])
    return station, context, obs, reference


def test_batched_kinematics_match_pinocchio_and_drake(arm, pick_scene):
    rng = np.random.default_rng(1)
    q = rng.uniform(arm.q_lower, arm.q_upper, (6, 7))
    _, T_tcp = arm.fk(q)
    for qi, Ti in zip(q, T_tcp, strict=True):
        np.testing.assert_allclose(Ti, arm.tcp_pose_pinocchio(qi), atol=1e-12)
    # The mount: Drake's TCP on the station plant, base at a pose, equals ours in world.
    station, context, _, _ = pick_scene
    plant = station.plant
    pc = plant.GetMyMutableContextFromRoot(context.Clone())
    X_WB = np.array([0.3, -0.2, 0.7])
    plant.SetPositions(pc, station.base_instance, X_WB)
    for qi, Ti in zip(q[:3], T_tcp[:3], strict=True):
        plant.SetPositions(pc, station.arm_instance, np.concatenate([qi, [0.04, 0.04]]))
        p_W = plant.GetFrameByName("panda_hand_tcp").CalcPoseInWorld(pc).translation()
        np.testing.assert_allclose(p_W, _to_world(Ti[None, :3, 3], X_WB[None])[0], atol=1e-9)


def test_batched_ik_agrees_with_pinocchio_loop(arm):
    rng = np.random.default_rng(2)
    n = 40
    p = arm.home_tcp_B + rng.uniform(-0.35, 0.35, (n, 3))
    R = tcp_rotations(arm.home_yaw_B + rng.uniform(-1.0, 1.0, n))
    q0 = np.broadcast_to(arm.home_q, (n, 7))
    q_b, ok_b = arm.solve_ik(q0, p, R)
    q_p, ok_p = arm.solve_ik_pinocchio(q0, p, R)
    assert 0.3 < ok_b.mean() < 1.0  # some targets out of reach: the test can tell
    np.testing.assert_array_equal(ok_b, ok_p)
    np.testing.assert_allclose(q_b[ok_b], q_p[ok_b], atol=1e-8)
    _, T = arm.fk(q_b[ok_b])
    assert np.linalg.norm(T[:, :3, 3] - p[ok_b], axis=1).max() < 0.002
    assert np.all((q_b >= arm.q_lower) & (q_b <= arm.q_upper))


@pytest.mark.parametrize("mode", ["random", "best"])
def test_prediction_is_feasible_and_inside_the_region(mode, pick_scene):
    _, _, obs, _ = pick_scene
    predictor = make_predictor(Reachability(mode=mode), task="pick")
    prediction = predictor.predict(obs)
    d = prediction.diagnostics
    assert prediction.X_WB is not None and prediction.collision_free
    assert 0.0 < d["fraction_feasible"] < 1.0
    assert d["stage_counts"]["feasible"] == d["num_feasible"] == d["feasible_mask"].sum()
    targets = reach_targets("pick", obs.p_WTarget, obs.cloud, obs.X_WB)
    assert in_region_facing(prediction.X_WB, obs.p_WTarget, targets.approach_W, 0.55)[0]
    assert d["pinocchio_tcp_error_m"] < 0.002
    # Deterministic for a seed; another seed picks another pose.
    np.testing.assert_array_equal(predictor.predict(obs).X_WB, prediction.X_WB)
    if mode == "random":
        other = make_predictor(Reachability(seed=1), task="pick").predict(obs)
        assert not np.allclose(other.X_WB, prediction.X_WB)


def test_chosen_pose_passes_the_drake_cross_check(pick_scene):
    station, context, obs, _ = pick_scene
    config = Reachability(cross_check=True)
    predictor = make_predictor(config, task="pick", station=station, context=context)
    prediction = predictor.predict(obs)
    check = prediction.diagnostics["cross_checks"][-1]
    assert check["ok"] and prediction.X_WB is not None
    assert [t["name"] for t in check["targets"]] == ["pre_grasp", "grasp"]
    for t in check["targets"]:
        assert t["drake_ik_ok"] and t["pinocchio_tcp_error_m"] < 0.002
        assert t["pinocchio_arm_min_distance_m"] > 0.0


def test_base_inside_the_table_is_rejected(pick_scene, arm):
    station, context, obs, reference = pick_scene
    predictor = ReachabilityPredictor(Reachability(), task="pick", arm=arm)
    targets = reach_targets("pick", obs.p_WTarget, obs.cloud, obs.X_WB)
    # 0.35 m past the reference, toward the table: the base box is under the table top.
    inside = offset_pose(reference, 0.35, 0.0, 0.0)
    poses = np.stack([reference, inside])
    result = predictor.evaluate(poses, predictor.scene_points(obs), targets)
    assert result["feasible"].tolist() == [True, False]
    assert not result["footprint_free"][1]
    # Drake's check on the true geometry agrees: the base penetrates the table.
    check = drake_cross_check(
        station, context, inside, result["p_BT"][0], result["yaw_BT"][0],
        result["q"][0], targets, arm, Reachability(),
    )  # fmt: skip
    assert not check["ok"] and check["home_min_distance_m"] < 0.0


def test_arm_against_cloud_points_is_rejected(pick_scene, arm):
    """Points where a feasible candidate's wrist passes at the pre-grasp make it infeasible,
    while its footprint stays free."""
    _, _, obs, reference = pick_scene
    predictor = ReachabilityPredictor(Reachability(), task="pick", arm=arm)
    targets = reach_targets("pick", obs.p_WTarget, obs.cloud, obs.X_WB)
    xyz = predictor.scene_points(obs)
    poses = reference[None]
    result = predictor.evaluate(poses, xyz, targets)
    assert result["feasible"][0]
    frames, _ = arm.fk(result["q"][0, :1])
    wrist_B = frames[0, 6, :3, 3]  # joint 6: in front of the base, above the exclusion box
    assert wrist_B[0] > 0.3 and wrist_B[2] > obs.p_WTarget[2] + 0.2
    obstacle = _to_world(wrist_B[None] + np.random.default_rng(0).normal(0, 0.01, (50, 3)), poses)
    blocked = predictor.evaluate(poses, np.concatenate([xyz, obstacle]), targets)
    assert blocked["footprint_free"][0] and blocked["ik_reached"][0]
    assert not blocked["feasible"][0]


def test_ik_backends_give_the_same_prediction(pick_scene, arm):
    _, _, obs, _ = pick_scene
    config = Reachability(num_samples=48)
    a = ReachabilityPredictor(config, task="pick", arm=arm).predict(obs)
    b = ReachabilityPredictor(
        Reachability(num_samples=48, ik_backend="pinocchio"), task="pick", arm=arm
    ).predict(obs)
    np.testing.assert_array_equal(a.X_WB, b.X_WB)
    assert a.diagnostics["num_feasible"] == b.diagnostics["num_feasible"]


def test_reach_targets(pick_scene, arm):
    station, context, obs, _ = pick_scene
    for task in task_names():
        targets = reach_targets(task, obs.p_WTarget, obs.cloud, obs.X_WB, arm.home_tcp_B)
        p_B, yaw_B = targets.in_base_frame(np.zeros((2, 3)), arm.home_yaw_B)
        assert p_B.shape == (2, len(targets.targets), 3) and np.all(np.isfinite(p_B))
        assert np.all(np.abs(yaw_B - arm.home_yaw_B) <= np.pi / 2 + 1e-9)
    # Pick: the grasp yaw follows the box's long axis, estimated from the cloud (mod π).
    R_WO = station.plant.EvalBodyPoseInWorld(
        station.plant.GetMyContextFromRoot(context), station.plant.GetBodyByName("chip_box_link")
    ).rotation()
    long_axis = R_WO.matrix()[:, 1]
    grasp = reach_targets("pick", obs.p_WTarget, obs.cloud, obs.X_WB).targets[1]
    error = (grasp.yaw_W - np.arctan2(long_axis[1], long_axis[0]) + np.pi / 2) % np.pi - np.pi / 2
    assert abs(error) < np.radians(8)
    assert grasp.p_WT[2] == pytest.approx(obs.p_WTarget[2] + 0.03)
    with pytest.raises(ValueError, match="known"):
        reach_targets("juggle", obs.p_WTarget)


def test_clear_errors():
    with pytest.raises(ValueError, match="mode"):
        make_predictor(Reachability(mode="greedy"), task="pick")
    with pytest.raises(ValueError, match="station and context"):
        make_predictor(Reachability(cross_check=True), task="pick")
    with pytest.raises(ValueError, match="unknown predictor config"):
        make_predictor(object())
    empty = PointCloudXYZRGB(np.zeros((0, 3)), np.zeros((0, 3), np.uint8))
    with pytest.raises(ValueError, match="target_hint"):
        make_predictor(Reachability(), task="pick").predict(Observation(empty, np.zeros(3)))


def test_in_a_predictor_system(pick_scene, arm):
    _, _, obs, _ = pick_scene
    predictor = ReachabilityPredictor(Reachability(num_samples=64), task="pick", arm=arm)
    builder = DiagramBuilder()
    system = builder.AddSystem(PredictorSystem(predictor))
    diagram = builder.Build()
    sc = system.GetMyContextFromRoot(diagram.CreateDefaultContext())
    system.GetInputPort("point_cloud").FixValue(sc, AbstractValue.Make(obs.cloud.to_drake()))
    system.GetInputPort("base.pose_measured").FixValue(sc, obs.X_WB)
    system.GetInputPort("target_hint").FixValue(sc, obs.p_WTarget)
    pose = system.GetOutputPort("target_pose").Eval(sc)
    np.testing.assert_allclose(pose, predictor.predict(obs).X_WB, atol=1e-5)


def test_scenario_tags_carry_the_new_fields():
    from n2m_drake.scenario import load_scenario

    scenario = load_scenario(data="{predictor: !Reachability {mode: best, ik_iterations: 15}}")
    assert isinstance(scenario.predictor, Reachability)
    assert (scenario.predictor.mode, scenario.predictor.ik_iterations) == ("best", 15)
    scenario = load_scenario(
        data="{predictor: !MobiPi {demos: outputs/demos/pick, paper_budget: true, kappa: 0.5}}"
    )
    assert scenario.predictor.paper_budget and scenario.predictor.kappa == 0.5
