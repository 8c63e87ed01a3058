"""What every task module provides, and the shared checks (collisions, timeouts).

A task owns its scene (``diagrams/<name>.yaml``, randomized by the trial seed),
its reference pose(s) — where the demonstrations were recorded, the paper's
"Oracle" pose — the success predicate, failure detection and the scripted
expert. Tasks are plain Python over a built :class:`~n2m_drake.station.Station`
and a root context.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np
from pydrake.multibody.tree import BodyIndex

from n2m_drake.paths import DIAGRAMS_DIR
from n2m_drake.scenario import Scenario, ScenarioError, load_scenario

# Sequences of manipulation tasks (the scenario task names them; each stage is a task).
SEQUENCES = {"pick_drop": ("pick", "drop")}


def stages(name: str) -> tuple[str, ...]:
    """The manipulation tasks a scenario task runs: its stages, or the task itself."""
    return SEQUENCES.get(name, (name,))


# Robot bodies allowed to touch the scene (they do the manipulating).
MANIPULATING_BODIES = ("panda_leftfinger", "panda_rightfinger", "panda_hand")


@dataclass
class TaskStatus:
    """``done`` with ``success`` or a failure ``reason`` (``None`` while running)."""

    done: bool = False
    success: bool = False
    reason: str | None = None


class Task(ABC):
    """A manipulation task; subclasses set ``name`` and implement the abstract methods."""

    name: str = ""
    timeout_s: float = 15.0
    #: Number of preference modes (reference poses), K of the GMM.
    num_modes: int = 1
    #: Demonstrations start uniformly within ±(depth m, lateral m, yaw deg) of a reference
    #: pose (depth along its heading, lateral across it), as in practice: RoboCasa jitters
    #: demo starts ±15 cm along the fixture and ±5 cm in depth. The basin a learned policy
    #: gets is about this wide (±3 cm / 3° gave ±5 × ±2.5 cm, ~5°: too narrow for any
    #: predictor). Each task sets and justifies its own.
    demo_spread: tuple[float, float, float] = (0.08, 0.12, 10.0)

    def scenario(
        self, seed: int, overrides: str | None = None, layout: str | None = None
    ) -> Scenario:
        """The task's scenario with ``seed`` (and optional YAML overrides).

        ``layout`` names another scenario of ``diagrams/`` that runs this task — a sequence
        with it as a stage, e.g. ``pick_drop`` for drop — whose scene (directives,
        randomization and appearance) replaces the task's own; the robot, cameras and
        everything else stay the task's. So a model is trained or evaluated in the layouts
        a sequence uses.
        ``overrides`` and a layout together are refused (which scene would win is unclear).
        """
        scenario = load_scenario(filename=DIAGRAMS_DIR / f"{self.name}.yaml", data=overrides)
        if layout and layout != self.name:
            if overrides:
                raise ScenarioError("scenario overrides and a layout cannot be combined")
            scene = load_scenario(filename=DIAGRAMS_DIR / f"{layout}.yaml")
            if self.name not in stages(scene.task):
                raise ScenarioError(
                    f"layout {layout!r} runs {stages(scene.task)}, not {self.name!r}: a layout "
                    "must be a scenario whose task is this one or has it as a stage"
                )
            scenario.directives, scenario.randomization = scene.directives, scene.randomization
            scenario.appearance = scene.appearance
        scenario.seed = int(seed)
        return scenario

    @abstractmethod
    def target_position(self, station, context) -> np.ndarray:
        """World position of the manipulation target (object, handle, …)."""

    @abstractmethod
    def reference_poses(self, station, context) -> np.ndarray:
        """(K, 3) base poses [x, y, θ] (world) from which demonstrations are recorded."""

    def reset(self, station, context, rng: np.random.Generator) -> None:
        """Task-specific initial state after the base is placed (default: none)."""
        return None

    @abstractmethod
    def make_monitor(self, station, context) -> TaskMonitor:
        """A fresh, stateful success/failure checker for one rollout."""

    @abstractmethod
    def make_expert(self, station):
        """The scripted expert: a policy whose observations include ground truth."""

    @abstractmethod
    def privileged_observation(self, station, body_poses, X_WB) -> dict:
        """Ground-truth observation entries for the expert (never given to learned policies)."""


class TaskMonitor(ABC):
    """Checks a running rollout; ``check`` is called every policy step."""

    def __init__(self, station, timeout_s: float):
        self.station = station
        self.timeout_s = timeout_s
        plant = station.plant
        robot = set()
        for instance in (station.base_instance, station.arm_instance):
            robot.update(int(i) for i in plant.GetBodyIndices(instance))
        allowed = {
            int(plant.GetBodyByName(n, station.arm_instance).index()) for n in MANIPULATING_BODIES
        }
        self._robot = robot
        self._non_manipulating = robot - allowed

    def collision(self, context) -> str | None:
        """Names the first contact between a non-manipulating robot body and the scene."""
        station = self.station
        results = station.plant.get_contact_results_output_port().Eval(
            station.plant.GetMyContextFromRoot(context)
        )
        for i in range(results.num_point_pair_contacts()):
            info = results.point_pair_contact_info(i)
            a, b = int(info.bodyA_index()), int(info.bodyB_index())
            for robot_body, other in ((a, b), (b, a)):
                if robot_body in self._non_manipulating and other not in self._robot:
                    names = [
                        station.plant.get_body(BodyIndex(k)).name() for k in (robot_body, other)
                    ]
                    return f"collision:{names[0]}-{names[1]}"
        return None

    def check(self, context) -> TaskStatus:
        t = context.get_time()
        status = self.task_status(context)
        if status.done:
            return status
        reason = self.collision(context)
        if reason is not None:
            return TaskStatus(done=True, success=False, reason=reason)
        if t >= self.timeout_s:
            return TaskStatus(done=True, success=False, reason="timeout")
        return status

    @abstractmethod
    def task_status(self, context) -> TaskStatus:
        """Task-specific success / failure (dropped object, …)."""
