"""Reposition-then-manipulate trials: does the predicted base pose make the policy succeed?

    python -m n2m_drake.experiments.reposition --task pick \\
        --predictors n2m oracle reachability heuristic stay --trials 50 \\
        --output artifacts/reposition/pick.json

Trial i (seed ``seed * 1_000_000 + i``; the default ``--seed 1000`` keeps these scenes apart
from every collection, which use base seeds 0–999) builds the task's randomized scene with the
task state of that seed (drawer/door openings, the box in the hand for drop), stands the base
at a navigation end pose (a seeded task-area draw around reference pose i mod K, the robot
free and the target seen by the head camera: `policies.rollout.task_area_poses`; close_drawer
alternates its two sides), captures the head camera's cloud there — the real view, what the
sequence's predictor reads — asks each predictor for a base pose, and rolls the task's policy
out from that pose in the same scene. The base is placed at the predicted pose directly:
planning is the sequencer's part. A trial whose predictor finds no collision-free pose is a
recorded failure (``no_pose``), not an error.

Trials run in ``--workers`` local processes, or on a Ray cluster with ``--backend ray``
(``--ray_address``; without it a local Ray): the same seeds give the same rows on both
(`n2m_drake.backends`). A trial that raises or whose worker dies is retried once, then
recorded as failed (``error``; every predictor ``trial_error``). The output JSON is rewritten
atomically after every trial, and a rerun resumes, redoing nothing finished except failed
trials; predictors are columns over the same scenes, so a rerun may add predictors, and one
whose own inputs changed (a retrained N2M checkpoint) is run again alone, the other columns
kept (`reposition_resume`; other scenes or policy, or fewer ``--trials`` than the output
holds, are an error). ``n2m`` uses
``--checkpoint`` (default ``artifacts/checkpoints/<task>.pt``); ``mobipi`` scores renders of
the trial's scene against the first frames of ``--mobipi_demos`` (default
``outputs/demos/<task>_wide``, the policy's demonstrations) with the policy's encoder;
``--policy`` defaults to the task's shipped CNN. The summary gives successes with 95 %
intervals per predictor and, for several reference poses, which mode each predicted pose
went to. ``--layout pick_drop`` runs the trials in the full job's scenes instead of the
task's own (the scene of `Task.scenario`'s layout; e.g. drop with pick_drop's table in view).
``--vary appearance --layout_seed L`` keeps every trial in the layout of seed L and gives each
its own furniture colours (the trial's seed; `n2m_drake.scene`): the generalization study's
unseen scenes of the appearance group (the default, ``--vary layout``, is the layout group's:
every trial its own layout, the models' own colours).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
from pathlib import Path

import numpy as np

from n2m_drake.backends import BACKENDS, Backend, TaskFailed, run_tasks
from n2m_drake.cli import UserError, add_workers_argument, check_output_file, positive_int, run_main
from n2m_drake.experiments.reposition_resume import merge_previous, missing_columns
from n2m_drake.experiments.reposition_trial import (
    PREDICTORS,
    RepositionTrial,
    failed_row,
    predictor_configs,
    probe_scene,
    run_reposition_trial,
    trial_predictor,
)
from n2m_drake.n2m.inference import INFERENCE_VERSION
from n2m_drake.paths import repo_path, shipped_n2m_checkpoint, shipped_policy
from n2m_drake.policies.rollout import (
    NAVIGATION_RULE,
)
from n2m_drake.policies.trials import (
    PolicySpec,
    check_policy,
    wilson_interval,
    worker_init,
)
from n2m_drake.runs import write_json
from n2m_drake.scene import SceneGroup, add_vary_arguments
from n2m_drake.tasks import make_task, task_names

DEFAULT_SEED = 1000


def summarize(rows: list[dict], predictors, num_modes: int = 1) -> dict:
    """Per predictor: successes, trials, 95 % interval, no-pose and trial-error counts and
    (K ≥ 2) the modes its poses went to."""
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
            "trial_errors": sum(r.get("reason") == "trial_error" for r in results),
        }
        if num_modes > 1:
            modes = [r["mode"] for r in results if r.get("mode") is not None]
            entry["mode_counts"] = np.bincount(modes, minlength=num_modes).tolist()
        summary[name] = entry
    return summary


def _digest(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]


def scene_params(
    task_name: str, policy: str, seed: int, layout: str | None = None,
    scenes: SceneGroup | None = None,
) -> dict:  # fmt: skip
    """The parameters that fix every trial's scene (`SCENE_KEYS`): a file of trials with
    others holds other scenes. The policy is named by its path and its contents' digest (a
    retrained policy at the same path is another one)."""
    layout = None if layout == task_name else layout
    params = {"task": task_name, "policy": policy, "seed": seed, "navigation": NAVIGATION_RULE}
    if layout:
        params["layout"] = layout
    if scenes is not None and scenes != SceneGroup():
        params["scenes"] = scenes.params()
    if policy != "expert":
        params["policy_sha256"] = _digest(repo_path(policy))
    return params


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
    backend: str = "local",
    ray_address: str | None = None,
    mobipi_demos: str | None = None,
    layout: str | None = None,
    scenes: SceneGroup | None = None,
) -> dict:
    """Runs (or resumes, from `output`) the trials; returns the result dict. `layout`: the
    scenes of another scenario that runs the task (`Task.scenario`), e.g. ``pick_drop``.
    `scenes`: what the trials' scenes vary in (a group without a scene count: every trial its
    own scene; see the module docstring)."""
    scenes = scenes or SceneGroup()
    if scenes.count is not None:
        raise UserError("reposition trials are each their own scene: no scene count")
    spec = PolicySpec() if policy == "expert" else PolicySpec("learned", str(repo_path(policy)))
    check_policy(spec)
    layout = None if layout == task_name else layout  # the task's own scenes
    if layout:
        make_task(task_name).scenario(0, layout=layout)  # a bad layout fails here, clearly
        if scenes != SceneGroup():
            raise UserError("--layout and --vary appearance cannot be combined")
    make_task(task_name).scenario(0, scenes.overrides(None, 0))
    probe = RepositionTrial(0, task_name, 0, tuple(predictors), spec, checkpoint, mobipi_demos)
    if "n2m" in predictors:
        trial_predictor(probe, "n2m")  # a bad checkpoint fails here, not in a worker
    if "mobipi" in predictors:
        demos = predictor_configs(task_name, checkpoint, spec, mobipi_demos)["mobipi"].demos
        if not (repo_path(demos) / "manifest.json").is_file():
            raise UserError(
                f"--mobipi_demos: no demonstrations in {demos} (Mobi-π scores views against "
                "the policy's training observations; collect them with policies.collect_demos)"
            )
        try:  # here, not in every trial: bad demos or encoder fail once, clearly
            trial_predictor(probe, "mobipi", *probe_scene(task_name))
        except ValueError as e:
            raise UserError(f"--mobipi_demos: {e}") from None
    params = {
        "predictors": list(predictors),
        "checkpoint": checkpoint or shipped_n2m_checkpoint(task_name),
        **scene_params(task_name, policy, seed, layout, scenes),
    }
    # The files' contents, not only their paths: a retrained checkpoint at the same path must
    # not resume (and silently keep) trials of the old one.
    if "n2m" in predictors:
        params["checkpoint_sha256"] = _digest(repo_path(params["checkpoint"]))
        params["n2m_inference"] = INFERENCE_VERSION
    if "mobipi" in predictors:
        params["mobipi_demos"] = demos
        params["mobipi_demos_sha256"] = _digest(repo_path(demos) / "manifest.json")
    rows: dict[int, dict] = {}
    requested = list(predictors)
    commands = [command] if command else []
    if output is not None and output.is_file() and output.stat().st_size > 0:
        previous = json.loads(output.read_text())
        # Every command that wrote columns into the file, oldest first.
        earlier = previous.get("commands") or [previous.get("command")]
        commands = [c for c in earlier if c] + [c for c in commands if c not in earlier[-1:]]
        rows, predictors, params, notes = merge_previous(
            previous, params, requested, f"--output: {output}"
        )
        for note in notes:
            print(f"{output}: {note}", file=sys.stderr)
        if rows and max(rows) >= trials:
            raise UserError(
                f"--output: {output} already holds {max(rows) + 1} trials, more than "
                f"--trials {trials}; ask for at least as many, or use another --output"
            )
    num_modes = make_task(task_name).num_modes
    t0 = time.perf_counter()

    def result() -> dict:
        ordered = [rows[i] for i in sorted(rows)]
        return {
            **params,
            "params": params,
            "command": command,
            "commands": commands,
            "summary": summarize(ordered, predictors, num_modes),
            "trials": ordered,
            "wall_time_s": time.perf_counter() - t0,
        }

    todo = (
        RepositionTrial(
            index=i,
            task=task_name,
            seed=seed * 1_000_000 + i,
            predictors=needed,
            policy=spec,
            checkpoint=checkpoint,
            mobipi_demos=mobipi_demos,
            layout=layout,
            overrides=scenes.overrides(None, seed * 1_000_000 + i),
        )
        for i in range(trials)
        if (needed := missing_columns(rows.get(i), requested))
    )

    def on_row(trial: RepositionTrial, row: dict | TaskFailed) -> None:
        old = rows.get(trial.index, {})
        if isinstance(row, TaskFailed):  # the columns it was to fill are failures
            failed = failed_row(trial, row)
            row = {**failed, "navigation_pose": old.get("navigation_pose")}
        elif "error" in old:
            old = {k: v for k, v in old.items() if k not in ("error", "attempts")}
        rows[trial.index] = {**old, **row}
        if output is not None:
            write_json(output, result())
        print(json.dumps({k: row[k]["success"] for k in trial.predictors} | {"trial": trial.index}))

    run_tasks(
        run_reposition_trial,
        todo,
        on_row,
        Backend(backend, workers=workers, address=ray_address),
        initializer=worker_init,
    )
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
    parser.add_argument(
        "--mobipi_demos", help="Mobi-π's reference observations (default outputs/demos/<task>_wide)"
    )
    parser.add_argument(
        "--layout",
        help="the scenes of another scenario that runs the task (e.g. pick_drop for pick, drop); "
        "Mobi-π's reference observations stay the demonstrations'",
    )
    add_vary_arguments(parser, "the trials' scenes")
    add_workers_argument(parser)
    parser.add_argument("--backend", choices=BACKENDS, default="local")
    parser.add_argument("--ray_address", help="Ray cluster (default: start a local Ray)")
    parser.add_argument("--output", type=Path, required=True)
    args = parser.parse_args(argv)
    if args.ray_address and args.backend != "ray":
        parser.error("--ray_address needs --backend ray")
    check_output_file(args.output)
    policy = args.policy or shipped_policy(args.task)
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
        backend=args.backend,
        ray_address=args.ray_address,
        mobipi_demos=args.mobipi_demos,
        layout=args.layout,
        scenes=SceneGroup(args.vary, args.layout_seed),
        command="python -m n2m_drake.experiments.reposition " + " ".join(map(str, given)),
    )
    write_json(args.output, result)
    print(json.dumps(result["summary"], indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(run_main(main))
