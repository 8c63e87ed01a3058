"""The ``sequence`` section of a Scenario: the stages and how the sequencer runs them.

Kept free of heavy imports (the scenario module imports it).
"""

from dataclasses import dataclass, field

from n2m_drake.paths import repo_path
from n2m_drake.predictors.config import N2M, PredictorConfig, Stay

# A policy entry that names the task's scripted expert instead of a learned checkpoint.
EXPERT_POLICY = "expert"


@dataclass
class StageConfig:
    """One manipulation stage of the sequence.

    Attributes:
        task: the stage's manipulation task (``pick``, ``drop``, ``close_drawer``,
            ``close_door``).
        predictor: where the base should stand for this stage, by YAML tag (``!N2M
            {checkpoint: …}``, ``!Reachability {mode: best}``, ``!Heuristic {}``, …). An N2M
            checkpoint must have been trained for this stage's task.
        policy: the stage's manipulation policy: a learned checkpoint (relative to the repo
            root; empty: ``artifacts/policies/<task>/cnn.pt``) or ``expert`` (the task's
            scripted expert, which reads ground truth).
    """

    task: str = "pick"
    predictor: PredictorConfig = field(default_factory=Stay)
    policy: str = ""


@dataclass
class SequenceConfig:
    """How the sequencer runs the stages (design §7).

    Attributes:
        stages: the stages in order. Empty: one stage, the scenario's ``task`` with the
            scenario's ``predictor`` (a multi-stage task such as pick_drop names its own).
        start_area_m: [x_min, x_max, y_min, y_max]: each trial starts the robot at a seeded
            uniform pose in this world rectangle (any yaw, footprint free in the first map);
            empty: ``robot.base.start_pose``.
        navigate_timeout_s: NAVIGATE gives up (outcome ``timeout``) after this long.
        reposition_timeout_s: same for REPOSITION.
        manipulate_timeout_s: MANIPULATE's budget; 0: the task's own timeout (a debug run
            may set a tiny one).
        settle_s: the base rests this long at the end of a planned trajectory.
        nav_pose_tries: navigation end poses drawn (each planned to) before NAVIGATE fails.
        replan_on_change: during REPOSITION, re-capture the head camera's view every
            ``replan_period_s``; when the scene changed — at least ``change_points`` points
            within 1 m of the target appeared or vanished (a view saw past where the other
            has a point, by more than ``change_margin_m``: `sequence.core.scene_changes`) —
            predict and plan again.
        replan_period_s: see ``replan_on_change``.
        change_points: see ``replan_on_change``.
        change_margin_m: see ``replan_on_change``.
        repredict_m: after REPOSITION, capture and predict once more from the pose reached;
            when that prediction lies farther than this (planar m) from the pose the base
            stands at, plan and drive there before MANIPULATE, else manipulate from here (a
            prediction from close up can be worse than one from the navigation pose, and
            the reverse; 0: off, one prediction per stage).
        arm_return_rate_radps: joint speed at which the arm goes back to its home
            configuration between stages (before the base moves).
        held_object_radius_m: head-camera points within this distance of the gripper are the
            held object, not an obstacle, when the sequencer maps the scene.
        period_s: the sequencer's update period (mode logic, monitors, collision checks).
    """

    stages: list[StageConfig] = field(default_factory=list)
    start_area_m: list[float] = field(default_factory=list)
    navigate_timeout_s: float = 30.0
    reposition_timeout_s: float = 15.0
    manipulate_timeout_s: float = 0.0
    settle_s: float = 0.5
    nav_pose_tries: int = 5
    replan_on_change: bool = False
    replan_period_s: float = 0.5
    change_points: int = 50
    change_margin_m: float = 0.05
    repredict_m: float = 0.0
    arm_return_rate_radps: float = 0.8
    held_object_radius_m: float = 0.2
    period_s: float = 0.1


def resolved_stages(scenario) -> list[StageConfig]:
    """The stages a scenario runs (its ``sequence.stages``, or its single task)."""
    if scenario.sequence.stages:
        return list(scenario.sequence.stages)
    return [StageConfig(task=scenario.task, predictor=scenario.predictor, policy="")]


def sequence_problems(scenario, known_tasks) -> list[tuple[str, str]]:
    """(field, problem) pairs of the sequence section; empty when it is usable.

    ``known_tasks``: the task names a stage may name. Whether the stages are the scenario
    task's own is checked by ``build_sequence`` (the task registry sits above the scenario).
    """
    problems = []
    seq = scenario.sequence
    if seq.stages and not isinstance(scenario.predictor, Stay):
        problems.append(
            (
                "predictor",
                "this scenario names a predictor per stage "
                "(sequence.stages[i].predictor); set them there, or all at once with "
                "run_sequence --predictor",
            )  # fmt: skip
        )
    for i, stage in enumerate(seq.stages):
        where = f"sequence.stages[{i}]"
        if stage.task not in known_tasks:
            problems.append((f"{where}.task", f"unknown task {stage.task!r}"))
        if isinstance(stage.predictor, N2M):
            if not stage.predictor.checkpoint:
                problems.append((f"{where}.predictor.checkpoint", "!N2M needs a checkpoint"))
            elif not repo_path(stage.predictor.checkpoint).is_file():
                path = repo_path(stage.predictor.checkpoint)
                problems.append((f"{where}.predictor.checkpoint", f"not found at {path}"))
        if stage.policy and stage.policy != EXPERT_POLICY and not repo_path(stage.policy).is_file():
            problems.append((f"{where}.policy", f"not found at {repo_path(stage.policy)}"))
    for name in (
        "navigate_timeout_s",
        "reposition_timeout_s",
        "replan_period_s",
        "arm_return_rate_radps",
        "period_s",
    ):
        if not getattr(seq, name) > 0:
            problems.append((f"sequence.{name}", f"must be positive, got {getattr(seq, name)}"))
    area = seq.start_area_m
    if area and (len(area) != 4 or area[0] > area[1] or area[2] > area[3]):
        problems.append(("sequence.start_area_m", f"expected [x_min, x_max, y_min, y_max], "
                         f"got {area}"))  # fmt: skip
    if seq.manipulate_timeout_s < 0:
        problems.append(("sequence.manipulate_timeout_s", "must be >= 0 (0: the task's own)"))
    if seq.nav_pose_tries < 1:
        problems.append(("sequence.nav_pose_tries", "must be at least 1"))
    if seq.change_points < 1 or not seq.change_margin_m > 0:
        problems.append(("sequence.change_points", "change_points >= 1, change_margin_m > 0"))
    return problems
