"""The full job: ``python -m n2m_drake.run_sequence --task pick_drop``.

Builds the sequence Diagram of ``diagrams/<task>.yaml`` (`sequence.builder.build_sequence`:
station + one predictor per stage + OMPL base planner + the stages' learned policies + the
Sequencer) and runs trials of it: per stage, NAVIGATE to a navigation end pose in the stage's
task area → PERCEIVE → PREDICT (the stage's predictor) → REPOSITION → MANIPULATE (the stage's
policy) → next stage, DONE or FAILED. pick_drop places the table and the bin in a 3 × 5 m
layout (seeded), the box on the table, the robot at a random start.

Writes a run directory ``<output_dir>/<date>/<time>_<task>_<predictor>_s<seed>/``: the
resolved ``scenario.yaml``, ``metrics.json`` (per trial, per stage: outcome, the mode that
failed and why, times, poses, plans, robot–scene contacts while the base moved),
``sankey.png`` (stage outcomes over the trials) and, with ``--meshcat_html``, a
self-contained ``meshcat.html`` of the first trial. Trial i uses seed ``--seed`` + i.
"""

from __future__ import annotations

import argparse
import copy
import shlex
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
from pydrake.geometry import Meshcat
from tqdm import tqdm

from n2m_drake.cli import UserError, add_workers_argument, check_output_dir, positive_int, run_main
from n2m_drake.cpu import cpu_info
from n2m_drake.paths import DIAGRAMS_DIR
from n2m_drake.policies.trials import worker_init
from n2m_drake.pool import run_pool
from n2m_drake.runs import make_run_dir, write_atomic, write_json
from n2m_drake.scenario import TASKS, ScenarioError, load_scenario, scenario_to_yaml
from n2m_drake.scenario import validate_scenario as validate
from n2m_drake.sequence.builder import check_stages, stage_label
from n2m_drake.sequence.config import resolved_stages
from n2m_drake.sequence.run import run_trial
from n2m_drake.sequence.sankey import plot_sankey


def apply_predictor(scenario, tag: str) -> None:
    """Sets every stage's predictor to the YAML tag ``tag`` (e.g. ``!Reachability {mode:
    best}``), parsed and validated like a scenario field."""
    try:
        predictor = load_scenario(data=f"{{predictor: {tag}}}").predictor
    except ScenarioError as e:  # name the flag, not the YAML string it became
        raise ScenarioError(f"--predictor {tag!r}: {str(e).split(': ', 1)[-1]}") from e
    if scenario.sequence.stages:
        for stage in scenario.sequence.stages:
            stage.predictor = copy.deepcopy(predictor)
    else:
        scenario.predictor = predictor
    validate(scenario)


def _trial(args: tuple[str, int, bool]) -> tuple[dict, str | None]:
    """One trial from a resolved scenario's YAML (what crosses the process boundary)."""
    scenario_yaml, seed, with_meshcat = args
    scenario = load_scenario(data=scenario_yaml)
    scenario.seed = seed
    meshcat = Meshcat() if with_meshcat else None
    metrics = run_trial(scenario, meshcat=meshcat)
    return metrics, (meshcat.StaticHtml() if meshcat is not None else None)


def summarize(trials: list[dict]) -> dict:
    """Per stage: trials that reached it, successes, failures by mode and reason."""
    summary = {"trials": len(trials), "successes": sum(t["success"] for t in trials)}
    stages = []
    for k, name in enumerate(r["stage"] for r in trials[0]["stages"]):
        records = [t["stages"][k] for t in trials]
        reached = [r for r in records if r["outcome"] != "not_reached"]
        stages.append(
            {
                "stage": name,
                "predictor": records[0]["predictor"],
                "reached": len(reached),
                "successes": sum(r["outcome"] == "success" for r in reached),
                "failed_in": dict(Counter(r["failed_in"] for r in reached if r["failed_in"])),
                "reasons": dict(Counter(r["reason"] for r in reached if r["reason"])),
                "base_motion_contacts": sum(r["base_motion_contacts"] for r in reached),
                "base_motion_checks": sum(r["base_motion_checks"] for r in reached),
                **_reference_summary(reached),
            }
        )
    summary["stages"] = stages
    return summary


def _reference_summary(records: list[dict]) -> dict:
    """How far the predicted poses were from the demonstrations' reference (median over the
    stages that got a prediction), and the policy's success from near (≤ 10 cm, ≤ 10°) and
    far poses: does the predictor stand the base in the policy's basin."""
    predicted = [r for r in records if r.get("reference_dist_m") is not None]
    if not predicted:
        return {"predicted": 0}
    dist = [r["reference_dist_m"] for r in predicted]
    yaw = [r["reference_yaw_deg"] for r in predicted]
    is_near = [r["reference_dist_m"] <= 0.10 and r["reference_yaw_deg"] <= 10 for r in predicted]
    near = [r for r, n in zip(predicted, is_near, strict=True) if n]
    far = [r for r, n in zip(predicted, is_near, strict=True) if not n]
    return {
        "predicted": len(predicted),
        "reference_dist_m_median": float(np.median(dist)),
        "reference_yaw_deg_median": float(np.median(yaw)),
        "near_reference": len(near),
        "near_reference_successes": sum(r["outcome"] == "success" for r in near),
        "far_successes": sum(r["outcome"] == "success" for r in far),
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m n2m_drake.run_sequence",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--task", choices=TASKS, default="pick_drop")
    parser.add_argument(
        "--scenario_file", type=Path, default=None, help="defaults to diagrams/<task>.yaml"
    )
    parser.add_argument("--scenario_text", default=None, help="YAML overrides")
    parser.add_argument(
        "--predictor", default=None, help="predictor tag for every stage, e.g. '!Heuristic {}'"
    )
    parser.add_argument("--seed", type=int, default=None, help="seed of the first trial")
    parser.add_argument("--trials", type=positive_int, default=1)
    add_workers_argument(parser, default=1)
    parser.add_argument("--output_dir", type=Path, default=Path("outputs"))
    parser.add_argument(
        "--meshcat_html", action="store_true", help="write meshcat.html of the first trial"
    )
    parser.add_argument(
        "--copy_to", type=Path, default=None,
        help="also copy scenario.yaml, metrics.json and sankey.png into this folder "
        "(e.g. artifacts/sequence/pick_drop/n2m, where the README's report reads them)",
    )  # fmt: skip
    args = parser.parse_args(argv)
    command = "python -m n2m_drake.run_sequence " + shlex.join(
        sys.argv[1:] if argv is None else argv
    )
    check_output_dir(args.output_dir)
    if args.copy_to is not None:
        check_output_dir(args.copy_to, "--copy_to")
    # ScenarioError (a UserError) names the field; run_main prints it as one line.
    scenario = load_scenario(
        filename=args.scenario_file or DIAGRAMS_DIR / f"{args.task}.yaml",
        data=args.scenario_text,
    )
    if scenario.task != args.task:
        raise UserError(f"--scenario_file is for task {scenario.task!r}, not {args.task!r}")
    if args.seed is not None:
        scenario.seed = args.seed
    if args.predictor is not None:
        apply_predictor(scenario, args.predictor)
    check_stages(scenario)  # before any worker starts
    labels = [stage_label(s.predictor) for s in resolved_stages(scenario)]
    label = "+".join(dict.fromkeys(labels))
    run_dir = make_run_dir(args.output_dir, scenario.task, label, scenario.seed)
    write_atomic(run_dir / "scenario.yaml", scenario_to_yaml(scenario))
    t0 = time.perf_counter()
    trials = []
    text = scenario_to_yaml(scenario)
    jobs = iter(
        [(text, scenario.seed + i, args.meshcat_html and i == 0) for i in range(args.trials)]
    )
    progress = tqdm(total=args.trials, desc=f"{scenario.task} {label}", unit="trial")

    def on_result(job, result):
        metrics, html = result
        trials.append(metrics)
        if html is not None:
            write_atomic(run_dir / "meshcat.html", html)
        progress.update()

    try:
        run_pool(_trial, lambda _: next(jobs, None), on_result, workers=args.workers,
                 initializer=worker_init)  # fmt: skip
    finally:
        progress.close()
    trials.sort(key=lambda m: m["seed"])
    summary = summarize(trials)
    summary["wall_time_s"] = time.perf_counter() - t0
    summary["command"] = command
    summary["task"] = scenario.task
    summary["machine"] = cpu_info()
    write_json(run_dir / "metrics.json", {"summary": summary, "trials": trials})
    plot_sankey(trials, run_dir / "sankey.png", title=f"{scenario.task}, {label}")
    if args.copy_to is not None:
        for name in ("scenario.yaml", "metrics.json", "sankey.png"):
            write_atomic(args.copy_to / name, (run_dir / name).read_bytes())
    print(f"[{scenario.task}] {label}: {summary['successes']}/{summary['trials']} trials done")
    for s in summary["stages"]:
        failed = ", ".join(f"{k} {v}" for k, v in s["reasons"].items()) or "none"
        print(
            f"  {s['stage']:<12} {s['predictor']:<12} {s['successes']}/{s['reached']} succeeded"
            f" (failures: {failed}; robot-scene contacts while the base moved: "
            f"{s['base_motion_contacts']} in {s['base_motion_checks']} checks)"
        )
        if s["predicted"]:
            print(
                f"  {'':<12} predicted pose to the reference: median "
                f"{s['reference_dist_m_median']:.3f} m / {s['reference_yaw_deg_median']:.1f}°; "
                f"within 10 cm / 10°: {s['near_reference']}/{s['predicted']} "
                f"({s['near_reference_successes']} succeeded), farther: "
                f"{s['far_successes']}/{s['predicted'] - s['near_reference']} succeeded"
            )
    print(f"run directory: {run_dir}  ({summary['wall_time_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(run_main(main))
