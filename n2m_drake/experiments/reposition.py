"""Reposition-then-manipulate trials: does the predicted base pose make the policy succeed?

    python -m n2m_drake.experiments.reposition --task pick \\
        --predictors n2m oracle reachability heuristic stay --trials 50 \\
        --output artifacts/reposition/pick.json

Trial i (seed ``seed * 1_000_000 + i``; the default ``--seed 1000`` keeps these scenes apart
from every collection, which use base seeds 0–999) builds the task's randomized scene with the
task state of that seed (drawer/door openings, the box in the hand for drop), stands the base
at a navigation end pose (a seeded task-area draw around reference pose i mod K, the target in
view, the robot free: `policies.rollout.task_area_poses`; close_drawer alternates its two
sides), captures the head camera's cloud there — the real view, what the sequence's predictor
reads — asks each predictor for a base pose, and rolls the task's policy out from that pose in
the same scene. The base is placed at the predicted pose directly: planning is the sequencer's
part. A trial whose predictor finds no collision-free pose is a recorded failure
(``no_pose``), not an error.

Trials run in ``--workers`` processes; the output JSON is rewritten atomically after every
trial, and a rerun of the same command resumes, redoing nothing finished (other parameters
in an existing output are an error). ``n2m`` uses ``--checkpoint`` (default
``artifacts/checkpoints/<task>.pt``); ``--policy`` defaults to the task's shipped CNN. The
summary gives successes with 95 % intervals per predictor and, for several reference poses,
which mode each predicted pose went to.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from n2m_drake.cli import UserError, check_output_file, positive_int, run_main
from n2m_drake.paths import repo_path
from n2m_drake.policies.rollout import (
    StartPose,
    build_rollout,
    place_robot,
    rollout,
    task_area_poses,
)
from n2m_drake.policies.trials import (
    PolicySpec,
    check_policy,
    make_policy,
    wilson_interval,
    worker_init,
)
from n2m_drake.pool import run_pool
from n2m_drake.predictors import make_predictor
from n2m_drake.predictors.base import Observation
from n2m_drake.predictors.config import N2M, Heuristic, Oracle, Reachability, Stay
from n2m_drake.runs import write_json
from n2m_drake.tasks import make_task, task_names

PREDICTORS = ("n2m", "stay", "oracle", "heuristic", "reachability")
NAV_STREAM = 7
DEFAULT_SEED = 1000


def predictor_configs(task_name: str, checkpoint: str | None = None) -> dict:
    return {
        "n2m": N2M(checkpoint=checkpoint or f"artifacts/checkpoints/{task_name}.pt"),
        "stay": Stay(),
        "oracle": Oracle(),
        "heuristic": Heuristic(),
        "reachability": Reachability(),
    }


@dataclass(frozen=True)
class RepositionTrial:
    index: int
    task: str
    seed: int
    predictors: tuple[str, ...]
    policy: PolicySpec
    checkpoint: str | None = None


_CACHE: dict = {}


def _predictor(task_name: str, name: str, checkpoint: str | None):
    key = (task_name, name, checkpoint)
    if key not in _CACHE:
        config = predictor_configs(task_name, checkpoint)[name]
        _CACHE[key] = make_predictor(config, task=task_name)
    return _CACHE[key]


def navigation_pose(task, station, context, seed: int, index: int) -> np.ndarray:
    """Trial `index`'s navigation end pose, around reference pose ``index mod K``."""
    rng = np.random.default_rng([seed, NAV_STREAM])
    return task_area_poses(task, station, context, rng, 1, index % task.num_modes, seed)[0]


def run_reposition_trial(trial: RepositionTrial) -> dict:
    """One trial in this process (see the module docstring); returns its JSON row."""
    task = make_task(trial.task)
    manipulation = make_policy(trial.policy, task)
    station, _, diagram = build_rollout(task, task.make_expert(None), trial.seed)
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
        prediction = _predictor(trial.task, name, trial.checkpoint).predict(observation)
        if prediction.X_WB is None:
            row[name] = {"success": False, "reason": "no_pose", "pose": None}
            continue
        pose = np.asarray(prediction.X_WB, dtype=float)
        outcome = rollout(task, manipulation, StartPose(world=tuple(pose)), trial.seed)
        row[name] = {
            "success": bool(outcome.success),
            "reason": outcome.reason,
            "pose": pose.tolist(),
            "mode": int(np.argmin(np.linalg.norm(references[:, :2] - pose[:2], axis=1))),
            "dist_reference_m": float(np.min(np.linalg.norm(references[:, :2] - pose[:2], axis=1))),
            "predict_s": prediction.time_s,
        }
    return row


def summarize(rows: list[dict], predictors, num_modes: int = 1) -> dict:
    """Per predictor: successes, trials, 95 % interval, no-pose count and (K ≥ 2) the modes
    its poses went to."""
    summary = {}
    for name in predictors:
        results = [r[name] for r in rows if name in r]
        s = sum(bool(r["success"]) for r in results)
        lo, hi = wilson_interval(s, len(results))
        entry = {
            "successes": s,
            "trials": len(results),
            "success_rate": s / len(results) if results else 0.0,
            "ci95": [lo, hi],
            "no_pose": sum(r.get("reason") == "no_pose" for r in results),
        }
        if num_modes > 1:
            modes = [r["mode"] for r in results if r.get("mode") is not None]
            entry["mode_counts"] = np.bincount(modes, minlength=num_modes).tolist()
        summary[name] = entry
    return summary


def _digest(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]


def run(
    task_name: str,
    predictors: list[str],
    trials: int,
    seed: int,
    policy: str,
    *,
    checkpoint: str | None = None,
    workers: int = 1,
    output: Path | None = None,
    command: str = "",
) -> dict:
    """Runs (or resumes, from `output`) the trials; returns the result dict."""
    spec = PolicySpec() if policy == "expert" else PolicySpec("learned", str(repo_path(policy)))
    check_policy(spec)
    if "n2m" in predictors:
        _predictor(task_name, "n2m", checkpoint)  # a bad checkpoint fails here, not in a worker
    params = {
        "task": task_name,
        "policy": policy,
        "predictors": list(predictors),
        "seed": seed,
        "checkpoint": checkpoint or f"artifacts/checkpoints/{task_name}.pt",
    }
    # The files' contents, not only their paths: a retrained checkpoint or policy at the same
    # path must not resume (and silently keep) trials of the old one.
    if "n2m" in predictors:
        params["checkpoint_sha256"] = _digest(repo_path(params["checkpoint"]))
    if spec.kind == "learned":
        params["policy_sha256"] = _digest(repo_path(policy))
    rows: dict[int, dict] = {}
    if output is not None and output.is_file() and output.stat().st_size > 0:
        previous = json.loads(output.read_text())
        if previous.get("params") != params:
            raise UserError(
                f"--output: {output} holds a run with {previous.get('params')}, not {params}; "
                "use the same parameters to resume, or another --output"
            )
        rows = {int(r["trial"]): r for r in previous.get("trials", [])}
    num_modes = make_task(task_name).num_modes
    t0 = time.perf_counter()

    def result() -> dict:
        ordered = [rows[i] for i in sorted(rows)]
        return {
            **params,
            "params": params,
            "command": command,
            "summary": summarize(ordered, predictors, num_modes),
            "trials": ordered,
            "wall_time_s": time.perf_counter() - t0,
        }

    todo = iter([i for i in range(trials) if i not in rows])

    def next_trial(in_flight: int) -> RepositionTrial | None:
        i = next(todo, None)
        if i is None:
            return None
        return RepositionTrial(
            i, task_name, seed * 1_000_000 + i, tuple(predictors), spec, checkpoint
        )

    def on_row(trial: RepositionTrial, row: dict) -> None:
        rows[trial.index] = row
        if output is not None:
            write_json(output, result())
        print(json.dumps({k: row[k]["success"] for k in predictors} | {"trial": trial.index}))

    run_pool(run_reposition_trial, next_trial, on_row, workers=workers, initializer=worker_init)
    return result()


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m n2m_drake.experiments.reposition",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--task", required=True, choices=task_names())
    parser.add_argument(
        "--predictors", nargs="+", choices=PREDICTORS, default=["n2m", "stay", "oracle"]
    )
    parser.add_argument("--trials", type=positive_int, default=10)
    parser.add_argument(
        "--seed", type=int, default=DEFAULT_SEED, help="base seed (scenes unseen in training)"
    )
    parser.add_argument(
        "--policy", help="expert or a checkpoint (default artifacts/policies/<task>/cnn.pt)"
    )
    parser.add_argument(
        "--checkpoint", help="N2M checkpoint (default artifacts/checkpoints/<task>.pt)"
    )
    parser.add_argument("--workers", type=positive_int, default=2)
    parser.add_argument("--output", type=Path, required=True)
    args = parser.parse_args(argv)
    check_output_file(args.output)
    policy = args.policy or f"artifacts/policies/{args.task}/cnn.pt"
    given = sys.argv[1:] if argv is None else argv
    result = run(
        args.task,
        args.predictors,
        args.trials,
        args.seed,
        policy,
        checkpoint=args.checkpoint,
        workers=args.workers,
        output=args.output,
        command="python -m n2m_drake.experiments.reposition " + " ".join(map(str, given)),
    )
    write_json(args.output, result)
    print(json.dumps(result["summary"], indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(run_main(main))
