"""The Sequencer's transitions, driven by a scripted predictor, policy and task monitor."""

import numpy as np
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import EventStatus

from n2m_drake.predictors.base import PosePrediction
from n2m_drake.scenario import load_scenario
from n2m_drake.sequence.builder import build_sequence
from n2m_drake.sequence.core import TERMINAL, Mode, sample_navigation_pose
from n2m_drake.tasks.base import TaskMonitor, TaskStatus
from n2m_drake.tasks.pick import BOX_BODY, PickTask

REACHED = [Mode.NAVIGATE, Mode.PERCEIVE, Mode.PREDICT, Mode.REPOSITION, Mode.MANIPULATE]


class ScriptedPredictor:
    """Returns `pose_fn(observation)` (None: no pose) and counts its calls."""

    name = "scripted"

    def __init__(self, pose_fn):
        self.pose_fn, self.calls = pose_fn, []

    def predict(self, observation):
        self.calls.append(np.array(observation.p_WTarget))
        pose = self.pose_fn(observation)
        return PosePrediction(None if pose is None else np.asarray(pose, float), pose is not None)


class ScriptedPolicy:
    """Holds the arm still (zero TCP deltas, gripper open); never renders."""

    uses_image = False

    def __init__(self):
        self.steps = 0

    def reset(self):
        pass

    def act(self, obs):
        self.steps += 1
        return np.zeros(5, np.float32)


class ScriptedMonitor(TaskMonitor):
    """Succeeds after `steps` checks (or fails with `reason`)."""

    def __init__(self, station, steps, reason=None):
        super().__init__(station, timeout_s=30.0)
        self.steps, self.reason, self.checks = steps, reason, 0

    def task_status(self, context):
        self.checks += 1
        if self.checks < self.steps:
            return TaskStatus()
        return TaskStatus(True, self.reason is None, self.reason)


class ScriptedPick(PickTask):
    def __init__(self, steps=3, reason=None):
        self.steps, self.reason = steps, reason

    def make_monitor(self, station, context):
        return ScriptedMonitor(station, self.steps, self.reason)


def run(pose_fn, *, task=None, overrides="", on_mode=None, max_time_s=40.0):
    scenario = load_scenario(
        filename="diagrams/pick.yaml",
        # 2 ms steps: nothing here depends on the grasp contact, and the tests run ~2x faster.
        data=f"{{seed: 2, plant_config: {{time_step: 0.002}}, "
        f"sequence: {{settle_s: 0.2 {overrides}}}}}",
    )
    sequence = build_sequence(scenario)
    predictor, policy = ScriptedPredictor(pose_fn), ScriptedPolicy()
    sequence.predictor_systems[0].predictor = predictor
    sequence.policy_controller.policies[0] = policy
    sequence.sequencer.stages[0].task = task or ScriptedPick()
    simulator = Simulator(sequence.diagram)
    context = simulator.get_mutable_context()
    sequencer = sequence.sequencer
    seq_context = sequencer.GetMyMutableContextFromRoot(context)
    sequencer.set_start(seq_context, sequence.station.base_pose(context))
    modes = []

    def monitor(root):
        mode = sequencer.mode(sequencer.GetMyContextFromRoot(root))
        if not modes or modes[-1] != mode:
            modes.append(mode)
            if on_mode is not None:
                on_mode(mode, sequence, root)
        if mode in TERMINAL:
            return EventStatus.ReachedTermination(sequencer, "done")
        return EventStatus.Succeeded()

    simulator.set_monitor(monitor)
    simulator.AdvanceTo(max_time_s)
    (record,) = sequencer.records(seq_context)
    return modes, record, predictor, policy, sequence, context


def reference_pose(observation):
    return observation.X_WRef_cheat[0]


def test_happy_path_visits_every_mode_in_order():
    seen = []

    def on_mode(mode, sequence, root):  # where NAVIGATE brought the base, the camera sees the box
        if mode == Mode.PERCEIVE:
            p_WBox = sequence.station.plant.EvalBodyPoseInWorld(
                sequence.station.plant_context(root),
                sequence.station.plant.GetBodyByName(BOX_BODY),
            ).translation()
            seen.append(sequence.station.target_visibility(root, p_WBox))

    # replan_on_change in a static scene: the views during REPOSITION change nothing.
    modes, record, predictor, policy, sequence, context = run(
        reference_pose, overrides=", replan_on_change: true, replan_period_s: 0.2", on_mode=on_mode
    )
    assert seen == [None]
    assert modes == [*REACHED, Mode.DONE]
    assert record["outcome"] == "success" and record["reason"] is None
    assert set(record["times_s"]) == {m.name.lower() for m in REACHED}
    assert len(predictor.calls) == record["predictions"] == 1 and record["replans"] == 0
    # The base drove to the predicted pose, then the policy ran (and only then).
    pose = sequence.station.base_pose(context)
    np.testing.assert_allclose(pose[:2], record["predicted_pose"][:2], atol=0.02)
    assert record["base_error_m"] < 0.02 and policy.steps >= 2
    assert [p["mode"] for p in record["plans"]] == ["navigate", "reposition"]
    assert record["base_motion_contacts"] == 0 and record["base_motion_checks"] > 10


def test_no_pose_fails_in_predict_and_the_policy_never_runs():
    modes, record, _, policy, _, _ = run(lambda obs: None)
    assert modes == [Mode.NAVIGATE, Mode.PERCEIVE, Mode.PREDICT, Mode.FAILED]
    assert (record["failed_in"], record["reason"]) == ("predict", "no_collision_free_pose")
    assert policy.steps == 0


def test_a_pose_in_the_table_fails_in_reposition_with_the_planner_reason():
    def in_the_table(obs):
        return [obs.p_WTarget[0], obs.p_WTarget[1], 0.0]

    modes, record, _, policy, _, _ = run(in_the_table)
    assert modes[-1] == Mode.FAILED and Mode.REPOSITION not in modes
    assert (record["failed_in"], record["reason"]) == ("reposition", "goal_in_collision")
    assert policy.steps == 0


def test_a_task_failure_ends_the_sequence_with_its_reason():
    modes, record, *_ = run(reference_pose, task=ScriptedPick(steps=2, reason="grasp_missed"))
    assert modes == [*REACHED, Mode.FAILED]
    assert (record["failed_in"], record["reason"]) == ("manipulate", "grasp_missed")


def test_replan_on_change_predicts_again_when_the_box_moves():
    """The box jumps 25 cm along the table while the base repositions: the sequencer sees the
    raised cells and asks the predictor again, whose answer follows the box."""

    def move(mode, sequence, root):
        if mode == Mode.REPOSITION and not moved:
            moved.append(True)
            station = sequence.station
            plant = station.plant
            X_WO = plant.EvalBodyPoseInWorld(
                plant.GetMyContextFromRoot(root), plant.GetBodyByName(BOX_BODY)
            )
            X_WO.set_translation(X_WO.translation() + [0.0, 0.25, 0.0])
            station.set_free_body_pose_in_world(root, BOX_BODY, X_WO)

    moved = []
    modes, record, predictor, *_ = run(
        reference_pose, overrides=", replan_on_change: true, replan_period_s: 0.2", on_mode=move
    )
    assert modes[-1] == Mode.DONE and moved
    assert record["replans"] == len(predictor.calls) - 1 >= 1
    assert np.linalg.norm(predictor.calls[-1][:2] - predictor.calls[0][:2]) > 0.2


def _second_look(offset_m):
    """The reference pose first, then (the second look) `offset_m` behind it."""
    calls = []

    def pose_fn(obs):
        x, y, theta = obs.X_WRef_cheat[0]
        back = offset_m if calls else 0.0
        calls.append(back)
        return [x - back * np.cos(theta), y - back * np.sin(theta), theta]

    return pose_fn


def test_a_far_second_prediction_moves_the_base_again():
    modes, record, predictor, policy, sequence, context = run(
        _second_look(0.3), overrides=", repredict_m: 0.15"
    )
    assert modes == [*REACHED[:4], Mode.PERCEIVE, Mode.PREDICT, Mode.REPOSITION, Mode.MANIPULATE,
                     Mode.DONE]  # fmt: skip
    assert record["outcome"] == "success" and record["moved_again"]
    assert len(predictor.calls) == record["predictions"] == 2
    assert [p["mode"] for p in record["plans"]] == ["navigate", "reposition", "reposition"]
    pose = sequence.station.base_pose(context)
    np.testing.assert_allclose(pose[:2], record["repredicted_pose"][:2], atol=0.02)
    assert record["predicted_pose"] == record["repredicted_pose"] and policy.steps >= 2


def test_a_near_second_prediction_keeps_the_base_where_it_stands():
    modes, record, _, policy, sequence, context = run(
        _second_look(0.05), overrides=", repredict_m: 0.15"
    )
    assert modes == [*REACHED[:4], Mode.PERCEIVE, Mode.PREDICT, Mode.MANIPULATE, Mode.DONE]
    assert not record["moved_again"] and record["predictions"] == 2
    assert [p["mode"] for p in record["plans"]] == ["navigate", "reposition"]
    pose = sequence.station.base_pose(context)
    np.testing.assert_allclose(pose[:2], record["predicted_pose"][:2], atol=0.02)
    assert np.hypot(*np.subtract(record["repredicted_pose"][:2], pose[:2])) > 0.03
    assert policy.steps >= 2


class AllFree:
    def are_free(self, poses):
        return np.ones(len(poses), dtype=bool)


def test_a_navigation_pose_is_one_the_target_is_seen_from():
    X_WRef, p_WTarget = np.zeros(3), np.array([0.55, 0.0, 0.8])
    asked = []

    def sees_from_far_back(pose):  # stands in for the rendered head camera
        asked.append(pose)
        return pose[0] < -0.3

    for seed in range(5):
        rng = np.random.default_rng(seed)
        nav = sample_navigation_pose(X_WRef, p_WTarget, AllFree(), rng, sees_from_far_back)
        assert nav[0] < -0.3
    assert any(pose[0] >= -0.3 for pose in asked)  # nearer candidates were asked and refused
    blind = sample_navigation_pose(
        X_WRef, p_WTarget, AllFree(), np.random.default_rng(0), lambda pose: False
    )
    assert blind is None  # a recorded no_free_navigation_pose, not an exception
