"""Run many rollouts, serially or in worker processes, with identical per-trial results.

Diagrams and Contexts don't pickle, so workers receive plain specs, build
everything themselves and cache the policy (a network is loaded once per
worker). Workers run in `n2m_drake.pool` (``spawn``, stopped cleanly by SIGTERM or
Ctrl-C) with one thread each for torch and BLAS. A trial's outcome depends only on its
spec, so ``workers=1`` and ``workers=2`` give the same per-trial results.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

from n2m_drake.policies.registry import load_policy
from n2m_drake.policies.rollout import Outcome, StartPose, rollout
from n2m_drake.pool import run_pool
from n2m_drake.tasks import make_task


@dataclass(frozen=True)
class PolicySpec:
    """``expert`` (the task's scripted expert) or a learned policy checkpoint."""

    kind: str = "expert"
    checkpoint: str | None = None

    def label(self) -> str:
        return "expert" if self.kind == "expert" else Path(self.checkpoint).stem


@dataclass(frozen=True)
class TrialSpec:
    index: int
    task: str
    start: StartPose
    seed: int
    record: bool = False
    action_noise_m: float = 0.0
    overrides: str | None = None  # scenario overrides (YAML), e.g. `scene.trial_appearance`


_POLICY_CACHE: dict = {}


def make_policy(spec: PolicySpec, task):
    """The policy a spec names (learned ones are loaded once per process and cached)."""
    if spec.kind == "expert":
        return task.make_expert(None)
    if spec.kind == "learned":
        key = (spec.kind, spec.checkpoint)
        if key not in _POLICY_CACHE:
            _POLICY_CACHE[key] = load_policy(spec.checkpoint)
        return _POLICY_CACHE[key]
    raise ValueError(f"unknown policy kind {spec.kind!r} (expert or learned)")


def check_policy(spec: PolicySpec) -> PolicySpec:
    """Loads a learned policy here, before any worker starts: a missing, corrupt or
    wrong-kind checkpoint is one `CheckpointError` naming the file (a user error), not one
    traceback per worker. The policy stays cached for trials run in this process."""
    if spec.kind != "expert":
        make_policy(spec, None)  # an unknown kind raises too
    return spec


def run_trial(trial: TrialSpec, policy_spec: PolicySpec) -> Outcome:
    """One trial in this process."""
    task = make_task(trial.task)
    policy = make_policy(policy_spec, task)
    return rollout(
        task,
        policy,
        trial.start,
        trial.seed,
        record=trial.record,
        action_noise_m=trial.action_noise_m,
        overrides=trial.overrides,
    )


def worker_init() -> None:
    """One thread each for BLAS and torch in a worker process (2-core machine)."""
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:
        pass


def run_trials(
    trials: Iterable[TrialSpec],
    policy_spec: PolicySpec,
    on_result: Callable[[TrialSpec, Outcome], None],
    *,
    workers: int = 1,
) -> None:
    """Calls ``on_result(trial, outcome)`` in this process as trials finish (any order with
    several workers). SIGTERM / SIGINT stop the workers after the finished trials were
    passed on and raise `cli.Interrupted` (see `n2m_drake.pool.run_pool`)."""
    queue = iter(list(trials))
    run_pool(
        functools.partial(run_trial, policy_spec=policy_spec),
        lambda in_flight: next(queue, None),
        on_result,
        workers=workers,
        initializer=worker_init,
    )


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95 % Wilson score interval of a success rate."""
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    denom = 1 + z**2 / n
    centre = (p + z**2 / (2 * n)) / denom
    half = z * ((p * (1 - p) / n + z**2 / (4 * n**2)) ** 0.5) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))
