"""Scenario loading: every shipped scenario loads; malformed ones fail naming the field."""

from pathlib import Path

import pytest

from n2m_drake.scenario import TASKS, Scenario, ScenarioError, load_scenario, scenario_to_yaml
from n2m_drake.tasks import make_task

DIAGRAMS = Path(__file__).resolve().parent.parent / "diagrams"


@pytest.mark.parametrize("task", TASKS)
def test_shipped_scenarios_load(task):
    scenario = load_scenario(filename=DIAGRAMS / f"{task}.yaml")
    assert scenario.task == task
    assert scenario.head_camera.width == 320 and scenario.head_camera.height == 240
    assert scenario.head_camera.focal_x() == pytest.approx(100.7)
    assert any(d.add_model and d.add_model.name == "room" for d in scenario.directives)


def test_scenario_text_overrides_file():
    scenario = load_scenario(
        filename=DIAGRAMS / "pick.yaml",
        data="{seed: 7, robot: {base: {start_pose: [0.1, 0.2, 0.3]}}}",
    )
    assert scenario.seed == 7
    assert scenario.robot.base.start_pose == [0.1, 0.2, 0.3]
    # Unmentioned fields keep the file's and the defaults' values.
    assert scenario.task == "pick"
    assert scenario.robot.arm.home_q == Scenario().robot.arm.home_q


def test_round_trip_through_yaml():
    scenario = load_scenario(filename=DIAGRAMS / "pick_drop.yaml")
    again = load_scenario(data=scenario_to_yaml(scenario))
    assert scenario_to_yaml(again) == scenario_to_yaml(scenario)


@pytest.mark.parametrize(
    "text, field",
    [
        ("{robot: {base: {start_pos: [0, 0, 0]}}}", "robot.base.start_pos"),
        ("{seed: abc}", "seed"),
        ("{robot: {base: {start_pose: [0, zero, 0]}}}", "robot.base.start_pose[1]"),
        ("{robot: {base: {start_pose: [0, 0]}}}", "robot.base.start_pose"),
        ("{task: fly}", "task"),
        ("{perception: {stitch_voxel_m: -1}}", "perception.stitch_voxel_m"),
        ("{robot: {arm: {home_q: [0, 0, 0]}}}", "robot.arm.home_q"),
        ("{randomization: [{model: nothing}]}", "randomization[0].model"),
        ("{appearance: [{model: nothing}]}", "appearance[0].model"),
        ("{appearance: [{model: table, value: [0.5, 1.5]}]}", "appearance[0].value"),
        ("{robot: {base_model: package://n2m_models/robot/missing.sdf}}", "robot.base_model"),
        (
            "{directives: [{add_model: {name: x, file: package://n2m_models/nope.sdf}}]}",
            "directives[0].add_model.file",
        ),
        (
            "{directives: [{add_model: {name: x, file: package://no_such_pkg/a.sdf}}]}",
            "no_such_pkg",
        ),
    ],
)
def test_malformed_scenarios_name_the_field(text, field):
    with pytest.raises(ScenarioError) as info:
        load_scenario(filename=DIAGRAMS / "pick.yaml", data=text)
    assert field in str(info.value)


def test_bad_tag_is_rejected():
    with pytest.raises(ScenarioError, match="renderer_class|RenderEngineFoo"):
        load_scenario(data="{head_camera: {renderer_class: !RenderEngineFoo {}}}")


def test_predictor_tags():
    scenario = load_scenario(data="{predictor: !Oracle {reference: 1}}")
    assert type(scenario.predictor).__name__ == "Oracle" and scenario.predictor.reference == 1
    assert type(load_scenario().predictor).__name__ == "Stay"
    with pytest.raises(ScenarioError, match="unknown tag !Orakel"):
        load_scenario(data="{predictor: !Orakel {}}")
    with pytest.raises(ScenarioError, match="predictor.num_sample"):
        load_scenario(data="{predictor: !N2M {num_sample: 3}}")
    with pytest.raises(ScenarioError, match="predictor.checkpoint.*not found"):
        load_scenario(data="{predictor: !N2M {checkpoint: artifacts/none.pt}}")


def test_unknown_top_level_key_is_rejected():
    with pytest.raises(ScenarioError, match="unknown field 'predictr'"):
        load_scenario(data="{predictr: {}}")


def test_invalid_yaml_is_rejected():
    with pytest.raises(ScenarioError, match="not valid YAML"):
        load_scenario(data="{seed: [1, 2")


def test_a_task_in_a_sequence_layout_takes_its_scene_and_keeps_its_robot():
    drop = make_task("drop")
    own = drop.scenario(3)
    laid = drop.scenario(3, layout="pick_drop")
    sequence = load_scenario(filename=DIAGRAMS / "pick_drop.yaml")

    def models(scenario):
        return [d.add_model.name for d in scenario.directives if d.add_model]

    assert laid.task == "drop" and laid.seed == 3
    assert models(laid) == models(sequence) == ["room", "table", "chip_box", "trash_bin"]
    assert [r.model for r in laid.randomization] == [r.model for r in sequence.randomization]
    # The robot stays the task's: drop's gripper starts closed around the box.
    assert laid.robot.arm.gripper_start_width_m == own.robot.arm.gripper_start_width_m == 0.0
    own_models = models(drop.scenario(3, layout="drop"))
    assert own_models == models(own) == ["room", "trash_bin", "chip_box"]


def test_a_layout_that_does_not_run_the_task_is_refused():
    with pytest.raises(ScenarioError, match="not 'close_drawer'"):
        make_task("close_drawer").scenario(0, layout="pick_drop")
    with pytest.raises(ScenarioError, match="does not exist"):
        make_task("drop").scenario(0, layout="no_such_scene")


def test_overrides_and_a_layout_together_are_refused():
    with pytest.raises(ScenarioError, match="cannot be combined"):
        make_task("drop").scenario(0, "{seed: 2}", layout="pick_drop")
