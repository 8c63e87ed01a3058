"""``build_sequence(scenario)``: the station composed with what decides (house style 5).

The Diagram holds the station (robot + sensors), one PredictorSystem per stage (each reads
the head camera's cloud and the base pose; hints and cheats come from the sequencer), the
stages' policies in one `StagePolicyController` (policy camera image, arm and gripper), the
OMPL base planner inside the `Sequencer`, and the sequencer itself, which commands the base
and chooses the active policy.

Configuration errors surface here, before anything runs, as ScenarioError naming the field:
stages that are not the scenario task's own, a checkpoint trained for another task (both
named), a policy checkpoint of another task.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

from pydrake.geometry import Meshcat
from pydrake.systems.framework import Diagram, DiagramBuilder

from n2m_drake.control.diff_ik import TcpKinematics
from n2m_drake.paths import repo_path, shipped_policy
from n2m_drake.planning.ompl_planner import BasePlanner
from n2m_drake.planning.trajectory import Limits
from n2m_drake.policies.learned import CheckpointError
from n2m_drake.policies.registry import load_policy
from n2m_drake.policies.rollout import connect_policy_controller
from n2m_drake.predictors import make_predictor
from n2m_drake.predictors.config import N2M, MobiPi, Reachability
from n2m_drake.predictors.mobipi import make_station_renderer
from n2m_drake.predictors.system import PredictorSystem
from n2m_drake.scenario import Scenario, ScenarioError
from n2m_drake.sequence.config import EXPERT_POLICY, StageConfig, resolved_stages
from n2m_drake.sequence.policy import StagePolicyController
from n2m_drake.sequence.sequencer import Sequencer, Stage
from n2m_drake.station import Station, build_station
from n2m_drake.tasks import make_task, stages


@dataclass
class Sequence:
    """A built sequence: the Diagram plus handles to its parts."""

    diagram: Diagram
    station: Station
    sequencer: Sequencer
    policy_controller: StagePolicyController
    predictor_systems: list[PredictorSystem]
    stages: list[StageConfig]
    tasks: list


def make_station_predictor(config, task_name: str, station: Station):
    """The predictor for ``config`` at a stage of task ``task_name``, given what it needs
    from the station (Mobi-π renders the station's policy camera; the Reachability
    cross-check solves IK on its plant)."""
    if isinstance(config, MobiPi):
        renderer = make_station_renderer(station, station.diagram.CreateDefaultContext())
        return make_predictor(config, task=task_name, renderer=renderer)
    if isinstance(config, Reachability):
        context = station.diagram.CreateDefaultContext() if config.cross_check else None
        return make_predictor(config, task=task_name, station=station, context=context)
    return make_predictor(config, task=task_name)


def stage_label(config) -> str:
    """A predictor's tag name (``N2M``, ``Reachability``, …)."""
    return type(config).__name__


def _stage_policy(stage: StageConfig, task, where: str):
    if stage.policy == EXPERT_POLICY:
        return task.make_expert(None), True
    path = stage.policy or shipped_policy(stage.task)
    try:
        return load_policy(repo_path(path), expect_task=stage.task), False
    except CheckpointError as e:
        raise ScenarioError(f"scenario field '{where}.policy': {e}") from e


def _where(scenario, k: int) -> str:
    return f"sequence.stages[{k}]" if scenario.sequence.stages else "<scenario>"


def check_stages(scenario: Scenario) -> list[StageConfig]:
    """The scenario's stages, checked before anything is built: they are the scenario task's
    own, every N2M checkpoint was trained for its stage's task and every policy checkpoint
    is for its stage's task. Raises ScenarioError naming the field (and both tasks)."""
    stage_configs = resolved_stages(scenario)
    expected = stages(scenario.task)
    if tuple(s.task for s in stage_configs) != tuple(expected):
        raise ScenarioError(
            f"scenario field 'sequence.stages': task {scenario.task!r} runs the stages "
            f"{list(expected)}, the scenario lists {[s.task for s in stage_configs]}"
        )
    for k, stage in enumerate(stage_configs):
        if isinstance(stage.predictor, N2M):
            _stage_predictor(stage.predictor, stage.task, None, _where(scenario, k))
        _stage_policy(stage, make_task(stage.task), _where(scenario, k))
    return stage_configs


def _stage_predictor(config, task_name: str, station, where: str):
    try:
        return make_station_predictor(config, task_name, station)
    except ValueError as e:  # e.g. an N2M checkpoint trained for another task
        raise ScenarioError(f"scenario field '{where}.predictor' (stage {task_name!r}): {e}") from e


def build_sequence(scenario: Scenario, meshcat: Meshcat | None = None) -> Sequence:
    """Builds the sequence Diagram for ``scenario`` (see the module docstring)."""
    scenario = copy.deepcopy(scenario)
    # The head camera renders when the sequencer or a predictor asks (no 10 Hz stream).
    scenario.head_camera.fps = 0.0
    stage_configs = check_stages(scenario)
    station = build_station(scenario, meshcat=meshcat)
    tasks = [make_task(s.task) for s in stage_configs]
    predictors, policies, privileged = [], [], []
    for k, (stage, task) in enumerate(zip(stage_configs, tasks, strict=True)):
        where = _where(scenario, k)
        predictors.append(_stage_predictor(stage.predictor, task.name, station, where))
        policy, is_expert = _stage_policy(stage, task, where)
        policies.append(policy)
        privileged.append(_privileged_fn(task, station) if is_expert else None)

    builder = DiagramBuilder()
    station_system = builder.AddSystem(station.diagram)
    base = scenario.robot.base
    limits = Limits(
        base.max_speed_mps,
        base.max_yaw_rate_radps,
        scenario.planner.max_accel_mps2,
        scenario.planner.max_yaw_accel_radps2,
    )
    sequencer = builder.AddNamedSystem(
        "sequencer",
        Sequencer(
            station,
            [Stage(t, stage_label(s.predictor)) for t, s in zip(tasks, stage_configs, strict=True)],
            BasePlanner(scenario.planner, stream=scenario.seed),
            scenario.sequence,
            limits,
            seed=scenario.seed,
        ),
    )
    builder.Connect(
        station_system.GetOutputPort("plant.state"), sequencer.GetInputPort("plant.state")
    )
    builder.Connect(
        station_system.GetOutputPort("plant.contact_results"),
        sequencer.GetInputPort("contact_results"),
    )
    builder.Connect(
        sequencer.GetOutputPort("base.pose_command"),
        station_system.GetInputPort("base.pose_command"),
    )
    camera = scenario.head_camera.name
    predictor_systems = []
    for k, (predictor, task) in enumerate(zip(predictors, tasks, strict=True)):
        system = builder.AddNamedSystem(
            f"stage{k}_{task.name}_predictor", PredictorSystem(predictor, task.num_modes)
        )
        builder.Connect(
            station_system.GetOutputPort(f"{camera}.point_cloud"),
            system.GetInputPort("point_cloud"),
        )
        builder.Connect(
            station_system.GetOutputPort("base.pose_measured"),
            system.GetInputPort("base.pose_measured"),
        )
        builder.Connect(
            sequencer.GetOutputPort(f"stage{k}.target_hint"), system.GetInputPort("target_hint")
        )
        builder.Connect(
            sequencer.GetOutputPort(f"stage{k}.reference_pose_cheat"),
            system.GetInputPort("reference_pose_cheat"),
        )
        builder.Connect(
            system.GetOutputPort("prediction"), sequencer.GetInputPort(f"stage{k}.prediction")
        )
        predictor_systems.append(system)

    policy_camera = scenario.policy_camera
    controller = builder.AddNamedSystem(
        "stage_policy",
        StagePolicyController(
            policies,
            privileged,
            TcpKinematics(station.plant, station.arm_instance, station.base_instance),
            scenario.robot.arm.home_q,
            return_rate_radps=scenario.sequence.arm_return_rate_radps,
            image_shape=(policy_camera.height, policy_camera.width),
            gripper_start_width_m=scenario.robot.arm.gripper_start_width_m,
        ),
    )
    connect_policy_controller(builder, station_system, controller, policy_camera.name)
    builder.Connect(sequencer.GetOutputPort("policy.stage"), controller.GetInputPort("stage"))
    for name in ("mode", "records"):
        builder.ExportOutput(sequencer.GetOutputPort(name), f"sequencer.{name}")
    diagram = builder.Build()
    diagram.set_name("sequence")
    sequencer.attach(diagram)
    return Sequence(
        diagram, station, sequencer, controller, predictor_systems, stage_configs, tasks
    )


def _privileged_fn(task, station):
    def privileged(body_poses, X_WB):
        return task.privileged_observation(station, body_poses, X_WB)

    return privileged
