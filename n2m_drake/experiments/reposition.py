"""Reposition-then-manipulate trials: does the predicted base pose make the policy succeed?

    python -m n2m_drake.experiments.reposition --task pick --predictors n2m stay oracle \\
        --trials 10 --output artifacts/reposition/pick.json

Trial i (seed ``seed * 1_000_000 + i``) builds the task's randomized scene, stands the base at
a navigation end pose (a seeded task-area draw with the target in view and the footprint free,
`run_sequence.navigation_end_pose`), captures the head camera's cloud there, asks each
predictor for a base pose, and rolls the task's policy out from that pose in the same scene
(the same seed). The base is placed at the predicted pose directly: planning is the sequencer's
part. Writes success counts with 95 % intervals per predictor, per-trial poses and outcomes.
``n2m`` uses ``artifacts/checkpoints/<task>.pt``; ``--policy`` defaults to the task's shipped
CNN. A trial whose predictor finds no collision-free pose is a recorded failure
(``no_pose``), not an error.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from n2m_drake.cli import check_output_file, positive_int, run_main
from n2m_drake.paths import repo_path
from n2m_drake.runs import write_json
from n2m_drake.tasks import task_names

PREDICTORS = ("n2m", "stay", "oracle", "heuristic", "reachability")


def make_predictors(names: list[str], task_name: str) -> dict:
    from n2m_drake.predictors import make_predictor
    from n2m_drake.predictors.config import N2M, Heuristic, Oracle, Reachability, Stay

    configs = {
        "n2m": N2M(checkpoint=f"artifacts/checkpoints/{task_name}.pt"),
        "stay": Stay(),
        "oracle": Oracle(),
        "heuristic": Heuristic(),
        "reachability": Reachability(),
    }
    unknown = sorted(set(names) - set(configs))
    if unknown:
        raise ValueError(f"unknown predictors {unknown}; choose from {sorted(configs)}")
    return {n: make_predictor(configs[n], task=task_name) for n in names}


def run(task_name: str, predictors: list[str], trials: int, seed: int, policy: str) -> dict:
    from n2m_drake.policies.rollout import StartPose, build_rollout, rollout
    from n2m_drake.policies.trials import PolicySpec, make_policy, wilson_interval
    from n2m_drake.predictors.base import Observation
    from n2m_drake.run_sequence import navigation_end_pose
    from n2m_drake.tasks import make_task

    task = make_task(task_name)
    spec = PolicySpec() if policy == "expert" else PolicySpec("learned", str(repo_path(policy)))
    manipulation = make_policy(spec, task)
    chosen = make_predictors(predictors, task_name)
    rows = []
    t0 = time.perf_counter()
    for i in range(trials):
        trial_seed = seed * 1_000_000 + i
        station, _, diagram = build_rollout(task, task.make_expert(None), trial_seed)
        context = diagram.CreateDefaultContext()
        nav = navigation_end_pose(station, context, task, trial_seed)
        station.set_base_pose(context, nav)
        observation = Observation(
            station.capture_cloud(context),
            nav,
            p_WTarget=task.target_position(station, context),
            X_WRef_cheat=task.reference_poses(station, context),
        )
        row = {"trial": i, "seed": trial_seed, "navigation_pose": nav.tolist()}
        for name, predictor in chosen.items():
            prediction = predictor.predict(observation)
            if prediction.X_WB is None:
                row[name] = {"success": False, "reason": "no_pose", "pose": None}
                continue
            outcome = rollout(
                task, manipulation, StartPose(world=tuple(prediction.X_WB)), trial_seed
            )
            row[name] = {
                "success": bool(outcome.success),
                "reason": outcome.reason,
                "pose": [float(v) for v in prediction.X_WB],
                "predict_s": prediction.time_s,
            }
        rows.append(row)
        print(json.dumps({k: row[k]["success"] for k in chosen} | {"trial": i}), flush=True)
    summary = {}
    for name in chosen:
        s = sum(r[name]["success"] for r in rows)
        lo, hi = wilson_interval(s, len(rows))
        summary[name] = {"successes": s, "trials": len(rows), "ci95": [lo, hi]}
    return {
        "task": task_name,
        "policy": policy,
        "summary": summary,
        "trials": rows,
        "wall_time_s": time.perf_counter() - t0,
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m n2m_drake.experiments.reposition", description=__doc__
    )
    parser.add_argument("--task", required=True, choices=task_names())
    parser.add_argument(
        "--predictors", nargs="+", choices=PREDICTORS, default=["n2m", "stay", "oracle"]
    )
    parser.add_argument("--trials", type=positive_int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--policy", help="expert or a checkpoint (default artifacts/policies/<task>/cnn.pt)"
    )
    parser.add_argument("--output", type=Path, required=True)
    args = parser.parse_args(argv)
    check_output_file(args.output)
    policy = args.policy or f"artifacts/policies/{args.task}/cnn.pt"
    result = run(args.task, args.predictors, args.trials, args.seed, policy)
    given = sys.argv[1:] if argv is None else argv
    result["command"] = "python -m n2m_drake.experiments.reposition " + " ".join(given)
    write_json(args.output, result)
    print(json.dumps(result["summary"], indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(run_main(main))
