"""One reposition trial (`experiments.reposition`): the scene, the navigation end pose, the
real head-camera capture there, every predictor's pose and the policy's rollout from it.
Runs in a worker process; the predictors are built once per process."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from n2m_drake.backends import TaskFailed
from n2m_drake.paths import shipped_n2m_checkpoint
from n2m_drake.policies.rollout import (
    StartPose,
    build_rollout,
    place_robot,
    rollout,
    task_area_poses,
)
from n2m_drake.policies.trials import PolicySpec, make_policy
from n2m_drake.predictors import make_predictor
from n2m_drake.predictors.base import Observation
from n2m_drake.predictors.config import N2M, Heuristic, MobiPi, Oracle, Reachability, Stay
from n2m_drake.predictors.mobipi import (
    MobiPiPredictor,
    load_reference_images,
    make_feature_extractor,
    make_station_renderer,
)
from n2m_drake.tasks import make_task

PREDICTORS = ("n2m", "stay", "oracle", "heuristic", "reachability", "mobipi")
NAV_STREAM = 7


def predictor_configs(
    task_name: str,
    checkpoint: str | None = None,
    policy: PolicySpec | None = None,
    mobipi_demos: str | None = None,
) -> dict:
    """Each predictor's config for `task_name`: N2M with `checkpoint`, Mobi-π scoring with the
    learned `policy`'s encoder (patch statistics for the expert) against `mobipi_demos`."""
    encoder = policy.checkpoint if policy is not None and policy.kind == "learned" else ""
    return {
        "n2m": N2M(checkpoint=checkpoint or shipped_n2m_checkpoint(task_name)),
        "stay": Stay(),
        "oracle": Oracle(),
        "heuristic": Heuristic(),
        "reachability": Reachability(),
        "mobipi": MobiPi(
            demos=mobipi_demos or f"outputs/demos/{task_name}_wide", checkpoint=encoder or ""
        ),
    }


@dataclass(frozen=True)
class RepositionTrial:
    index: int
    task: str
    seed: int
    predictors: tuple[str, ...]
    policy: PolicySpec
    checkpoint: str | None = None
    mobipi_demos: str | None = None
    layout: str | None = None
    overrides: str | None = None  # scenario overrides of the trial's scene group


_CACHE: dict = {}


def trial_predictor(trial: RepositionTrial, name: str, station=None, context=None):
    """The trial's predictor `name`, built once per process; Mobi-π is built per trial (it
    renders the trial's scene), its reference features once."""
    configs = predictor_configs(trial.task, trial.checkpoint, trial.policy, trial.mobipi_demos)
    config = configs[name]
    if name == "mobipi":
        key = ("mobipi-features", config.demos, config.checkpoint)
        if key not in _CACHE:
            images = load_reference_images(config.demos, config.num_references)
            _CACHE[key] = make_feature_extractor(config)(images)
        return MobiPiPredictor(
            config,
            task=trial.task,
            renderer=make_station_renderer(station, context),
            reference_features=_CACHE[key],
        )
    key = (trial.task, name, trial.checkpoint)
    if key not in _CACHE:
        _CACHE[key] = make_predictor(config, task=trial.task)
    return _CACHE[key]


def navigation_pose(task, station, context, seed: int, index: int) -> np.ndarray:
    """Trial `index`'s navigation end pose, around reference pose ``index mod K``."""
    rng = np.random.default_rng([seed, NAV_STREAM])
    return task_area_poses(task, station, context, rng, 1, index % task.num_modes, seed)[0]


def run_reposition_trial(trial: RepositionTrial) -> dict:
    """One trial in this process (see the module docstring); returns its JSON row."""
    task = make_task(trial.task)
    manipulation = make_policy(trial.policy, task)
    station, _, diagram = build_rollout(
        task, task.make_expert(None), trial.seed, layout=trial.layout, overrides=trial.overrides
    )
    context = diagram.CreateDefaultContext()
    nav = navigation_pose(task, station, context, trial.seed, trial.index)
    place_robot(task, station, context, nav, trial.seed)
    references = task.reference_poses(station, context)
    observation = Observation(
        station.capture_cloud(context),
        nav,
        p_WTarget=task.target_position(station, context),
        X_WRef_cheat=references,
    )
    row = {"trial": trial.index, "seed": trial.seed, "navigation_pose": nav.tolist()}
    for name in trial.predictors:
        prediction = trial_predictor(trial, name, station, context).predict(observation)
        if prediction.X_WB is None:
            row[name] = {
                "success": False,
                "reason": "no_pose",
                "pose": None,
                "predict_s": prediction.time_s,
            }
            continue
        pose = np.asarray(prediction.X_WB, dtype=float)
        outcome = rollout(
            task,
            manipulation,
            StartPose(world=tuple(pose)),
            trial.seed,
            layout=trial.layout,
            overrides=trial.overrides,
        )
        row[name] = {
            "success": bool(outcome.success),
            "reason": outcome.reason,
            "pose": pose.tolist(),
            "mode": int(np.argmin(np.linalg.norm(references[:, :2] - pose[:2], axis=1))),
            "dist_reference_m": float(np.min(np.linalg.norm(references[:, :2] - pose[:2], axis=1))),
            "predict_s": prediction.time_s,
        }
    return row


def failed_row(trial: RepositionTrial, failure: TaskFailed) -> dict:
    """The row of a trial that failed on every attempt: a failure for every predictor."""
    outcome = {"success": False, "reason": "trial_error", "pose": None}
    row = {"trial": trial.index, "seed": trial.seed, "navigation_pose": None}
    return (
        row
        | {"error": failure.error, "attempts": failure.attempts}
        | {name: dict(outcome) for name in trial.predictors}
    )


def probe_scene(task_name: str):
    """A station and context of the task's default scene (to build a predictor once)."""
    task = make_task(task_name)
    station, _, diagram = build_rollout(task, task.make_expert(None), 0)
    return station, diagram.CreateDefaultContext()
