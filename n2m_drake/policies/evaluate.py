"""Evaluate a manipulation policy from chosen base poses.

Examples::

    python -m n2m_drake.policies.evaluate --task pick --poses reference --trials 50
    python -m n2m_drake.policies.evaluate --task pick --policy expert --poses region:collection
    python -m n2m_drake.policies.evaluate --task pick --policy transformer --poses grid --trials 4

``--policy`` is ``expert``, a registered policy name (its shipped checkpoint
``artifacts/policies/<task>/<name>.pt``) or a checkpoint path; without it the
task's shipped default policy is used. ``--poses``: ``reference`` (offset 0
from the reference pose(s)), ``grid`` (a grid of offsets around the reference,
facing the target; ``--trials`` per cell) or ``region:<collection|reachability|
task_area>`` (one uniform draw per trial). Trial i has seed ``seed*1_000_000 + i``.
Writes ``<output_dir>/<date>/<time>_<task>_<policy>_s<seed>/metrics.json``.
"""

from __future__ import annotations

import argparse
import collections
import sys
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from n2m_drake.cli import (
    UserError,
    add_workers_argument,
    check_output_dir,
    check_output_file,
    nonneg_float,
    positive_float,
    positive_int,
    run_main,
)
from n2m_drake.paths import repo_path, shipped_policy
from n2m_drake.policies.rollout import StartPose
from n2m_drake.policies.trials import (
    PolicySpec,
    TrialSpec,
    check_policy,
    run_trials,
    wilson_interval,
)
from n2m_drake.runs import make_run_dir, write_json
from n2m_drake.scene import trial_appearance
from n2m_drake.tasks import make_task, task_names
from n2m_drake.tasks.regions import REGIONS

DEFAULT_POLICY = "cnn"


def resolve_policy(task: str, policy: str | None) -> PolicySpec:
    """Maps the --policy argument to a PolicySpec whose checkpoint is loaded and checked
    here (`check_policy`), before any worker starts: a missing, corrupt or wrong-kind file is
    a one-line user error."""
    if policy == "expert":
        return PolicySpec("expert")
    policy = policy or DEFAULT_POLICY
    path = Path(policy)
    if path.suffix != ".pt":
        path = repo_path(shipped_policy(task, policy))
    if not path.is_file():
        raise UserError(f"--policy: no policy checkpoint at {path} (train one with policies.train)")
    return check_policy(PolicySpec("learned", str(path)))


def grid_offsets(half_m: float, step_m: float, yaw_offsets_deg=(0.0,)) -> list[tuple]:
    """(dx, dy, dyaw) offsets on a square grid around the reference pose."""
    n = int(round(half_m / step_m))
    axis = np.arange(-n, n + 1) * step_m
    return [
        (float(dx), float(dy), float(np.radians(dyaw)))
        for dyaw in yaw_offsets_deg
        for dx in axis
        for dy in axis
    ]


def make_trials(
    task_name: str,
    poses: str,
    trials: int,
    seed: int,
    face_target: bool = True,
    random_appearance: bool = False,
    **grid,
) -> list[TrialSpec]:
    """Trial specs; grid cells face the target (``face_target``) or keep the reference
    pose's heading (tasks whose reference does not look straight at the target); with
    `random_appearance` each trial's furniture has colours of its own seed."""
    task = make_task(task_name)
    specs = []

    def add(start):
        i = len(specs)
        trial_seed = seed * 1_000_000 + i
        overrides = trial_appearance(trial_seed) if random_appearance else None
        specs.append(
            TrialSpec(index=i, task=task_name, start=start, seed=trial_seed, overrides=overrides)
        )

    if poses == "reference":
        for i in range(trials):
            add(StartPose(reference=i % task.num_modes))
    elif poses == "grid":
        for k in range(task.num_modes):
            for offset in grid_offsets(**grid):
                for _ in range(trials):
                    add(StartPose(offset=offset, reference=k, face_target=face_target))
    elif poses.startswith("region:"):
        region = poses.split(":", 1)[1]
        if region not in REGIONS:
            raise UserError(f"--poses: unknown region {region!r}; choose one of {sorted(REGIONS)}")
        for i in range(trials):
            add(StartPose(region=region, reference=i % task.num_modes))
    else:
        raise UserError(f"--poses must be reference, grid or region:<name>, got {poses!r}")
    return specs


def evaluate(task: str, policy_spec: PolicySpec, trials: list[TrialSpec], workers: int) -> dict:
    """Runs the trials; returns metrics (success rate, 95 % interval, per-trial outcomes)."""
    t0 = time.perf_counter()
    results = []
    bar = tqdm(total=len(trials), desc=f"eval {task} {policy_spec.label()}", unit="trial")

    def record(trial, outcome) -> None:
        results.append(
            {
                "index": trial.index,
                "offset": list(trial.start.offset),
                "reference": trial.start.reference,
                **outcome.to_dict(),
            }
        )
        bar.update(1)

    try:
        run_trials(trials, policy_spec, record, workers=workers)
    finally:
        bar.close()
    results.sort(key=lambda r: r["index"])
    n = len(results)
    successes = sum(r["success"] for r in results)
    reasons = collections.Counter(r["reason"] for r in results if not r["success"])
    return {
        "task": task,
        "policy": policy_spec.label(),
        "checkpoint": policy_spec.checkpoint,
        "num_trials": n,
        "successes": successes,
        "success_rate": successes / n if n else 0.0,
        "success_rate_ci95": list(wilson_interval(successes, n)),
        "failure_reasons": dict(reasons),
        "wall_time_s": time.perf_counter() - t0,
        "mean_trial_wall_time_s": float(np.mean([r["wall_time_s"] for r in results])) if n else 0.0,
        "trials": results,
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m n2m_drake.policies.evaluate",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--task", required=True, choices=task_names())
    parser.add_argument("--policy", default=None, help="expert | name | checkpoint.pt")
    parser.add_argument("--poses", default="reference")
    parser.add_argument("--trials", type=positive_int, default=20)
    add_workers_argument(parser)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--grid_half_m", type=nonneg_float, default=0.3)
    parser.add_argument("--grid_step_m", type=positive_float, default=0.1)
    parser.add_argument("--output_dir", type=Path, default=Path("outputs"))
    parser.add_argument("--copy_to", type=Path, default=None, help="also write metrics here")
    parser.add_argument(
        "--random_appearance", action="store_true",
        help="every trial in furniture colours of its own seed (policies.collect_demos)",
    )  # fmt: skip
    args = parser.parse_args(argv)
    check_output_dir(args.output_dir)
    if args.copy_to is not None:
        check_output_file(args.copy_to, "--copy_to")
    spec = resolve_policy(args.task, args.policy)
    trials = make_trials(
        args.task,
        args.poses,
        args.trials,
        args.seed,
        random_appearance=args.random_appearance,
        half_m=args.grid_half_m,
        step_m=args.grid_step_m,
    )
    metrics = evaluate(args.task, spec, trials, args.workers)
    metrics.update(
        poses=args.poses,
        seed=args.seed,
        random_appearance=args.random_appearance,
        command="python -m n2m_drake.policies.evaluate " + " ".join(argv or sys.argv[1:]),
    )
    run_dir = make_run_dir(args.output_dir, args.task, f"eval-{spec.label()}", args.seed)
    write_json(run_dir / "metrics.json", metrics)
    if args.copy_to is not None:
        write_json(args.copy_to, metrics)
    lo, hi = metrics["success_rate_ci95"]
    print(
        f"{args.task} / {spec.label()} / {args.poses}: "
        f"{metrics['successes']}/{metrics['num_trials']} = {metrics['success_rate']:.2f} "
        f"(95% CI {lo:.2f}-{hi:.2f}); "
        f"failures {metrics['failure_reasons']}"
    )
    print(f"metrics: {run_dir / 'metrics.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(run_main(main))
