"""N2M studies in closed loop: data efficiency (the paper's Q2) and the ablations.

    python -m n2m_drake.experiments.study --study data_efficiency --task pick \\
        --data outputs/n2m_rollouts/pick_v3 --seeds 3 --trials 50 \\
        --train_args "--steps 1200 --items_per_epoch 3200 --crop_radius_m 3.5 \\
                      --crop_min_height_m 0.03" \\
        --output_dir artifacts/studies/pick_data_efficiency

(``--steps``, not ``--epochs``, for data efficiency: an epoch is every kept view of the
training rollouts once, so with fixed epochs a run on 5 rollouts would take 1/14 of the
steps of one on 70.)

A study is a list of variants of one N2M training run on the same rollouts (``--data``):

=================  ==========================================================================
``data_efficiency``  ``--max_rollouts`` N ∈ 5, 10, 20, 40, 70 (the first N successes, train
                     and validation together), each with ``--seeds`` training seeds
``viewpoints``       M ∈ 0, 10, 30, 100, 300, 1000 candidate viewpoints (``--num_viewpoints``;
                     0: no viewpoint augmentation, the rollouts' own capture poses)
``view_source``      views re-rendered from the stitched cloud vs the simulator's camera
``positional``       the random planar transform of each sample on / off
``encoder``          Point-BERT-style / PointNet / PointNet++ (SSG)
``pretrained``       the encoder from ``--pretrained`` vs random initialisation
``generalization``   ``--max_scenes`` N ∈ 1 … 5 training scenes of a scene-group collection
                     (``n2m.data.collect --scenes 5``), ``--seeds`` seeds each; judged in
                     unseen scenes of the same group (the paper's Q3)
=================  ==========================================================================

The generalization study runs once per group, each on its own collection: ``--vary
appearance --layout_seed L`` (the furniture's colours change, the layout stays; tested in
layout L with colours no training scene had) or ``--vary layout`` (the layouts change, the
colours stay; tested in unseen layouts). The test scenes follow from the collection's
manifest. The paper's point at 0 scenes (no rollouts) has no N2M to judge: the Oracle and
Reachability lines, and the shipped checkpoints' Heuristic and Stay columns, stand for it.

Every variant is trained (``n2m.train``, one subprocess at a time, its log beside it; the flags
of ``--train_args`` are shared by all, a variant's own flags come last; one view cache,
``<output_dir>/viewpoint_cache``, where variants of one seed and view settings share entries)
and then judged where it
counts: `experiments.reposition` with N2M alone from the variant's checkpoint, ``--trials``
unseen scenes (base seed 1000, the same scenes for every variant). The Oracle and Reachability
run first on those scenes, as the reference lines. Nothing is redone: a finished training (its
``checkpoints/<variant>.metrics.json``) is kept, an interrupted one resumes (``--resume`` of its
run directory), and the reposition outputs resume trial by trial; each variant's n2m.train
flags are stored beside its checkpoint (``<variant>.study.json``), and a rerun with other flags
(other ``--train_args``, ``--quick`` or not) into the same ``--output_dir`` is refused rather
than mixed. A training that fails, or runs past twice its time budget + 15 min, is recorded
(``train_error``, the log's last line) and retried from scratch by the next run; a variant whose
evaluation fails is recorded (``eval_error``); the study goes on. SIGTERM / Ctrl-C stops the
study (also when only a training got it): the training keeps its run directory and the same
command resumes it, and the trials finished so far are kept. A training that its own
``--max_minutes`` stopped short of the epochs it asked for (a busy machine) is kept and
counted in the table ("cut by the time budget"): its figure is not the planned run's.
``results.json`` (atomic), ``table.md`` and ``success.png`` (success per value, mean ± std
over seeds, Oracle and Reachability as lines) are rewritten after every variant, from every
variant finished so far (a run beside it on other values included).
Study checkpoints are not committed (their metrics, configs and trials are): in a fresh clone a
finished variant's figures are read back from its trials, and a variant whose trials are
unfinished is an ``eval_error`` that says how to train it again. ``--reuse STUDY_DIR …`` copies
a variant that another study already ran with the same recipe (every n2m.train setting but the
output folder: the ablations' default run is one run) with its trials, instead of training it
again, and the Oracle and Reachability trials when they are of the same scenes.
``--values`` trains and judges only the values named (in the study's order; e.g.
``--values 0 300``: no augmentation and the default, before the rest of the sweep); variants of
other values whose training and trials are both finished stay in the results (read back,
nothing run), and ``results.json`` names the whole study's command (this one less
``--values``, which resumes and trains the rest; this run's is ``last_command``). Two
``--values`` runs of one study may run side by side on disjoint values: every write of
``results.json`` reads back all the finished variants, the other run's too, so the later
write holds both (a run starts with one such write when anything is finished).
``--quick``: the first two values, one seed, a training of a few steps and one trial each
(CI).
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from n2m_drake.backends import BACKENDS
from n2m_drake.cli import (
    StopSignalError,
    UserError,
    add_workers_argument,
    positive_int,
    run_main,
)
from n2m_drake.experiments import reposition
from n2m_drake.experiments.benchmark import mean_std
from n2m_drake.experiments.n2m_tables import load_json
from n2m_drake.experiments.reposition_resume import SCENE_KEYS
from n2m_drake.experiments.study_report import plot, table, without_values
from n2m_drake.experiments.study_spec import (
    DEFAULT_SEEDS,
    STUDY_NAMES,
    Variant,
    check_values,
    evaluation_scenes,
    studies,
    study_seeds,
    variants,
)
from n2m_drake.experiments.study_train import (
    budget_cut,
    check_stamp,
    checked_metrics,
    finished_summary,
    reuse_baselines,
    train_variant,
)
from n2m_drake.n2m.data.rollouts import fingerprint, read_manifest
from n2m_drake.paths import shipped_policy
from n2m_drake.runs import write_atomic, write_json
from n2m_drake.tasks import task_names

QUICK_TRIALS = 1
BASELINES = ("oracle", "reachability")


def aggregate(study: str, rows: list[dict], baselines: dict | None) -> dict:
    """Per value: the closed-loop success rate of each seed's run, mean ± std over seeds, the
    training epochs / minutes / best validation NLL means; the baselines' rates."""
    by_value: dict[str, list[dict]] = {}
    for row in rows:
        by_value.setdefault(row["value"], []).append(row)
    values = {}
    for value, group in by_value.items():
        done = [r for r in group if r.get("success_rate") is not None]
        mean, std = mean_std([r["success_rate"] for r in done])
        values[value] = {
            "success_rate_per_seed": [r["success_rate"] for r in done],
            "success_mean": mean,
            "success_std": std,
            "runs": len(done),
            "train_errors": sum("train_error" in r for r in group),
            "trials": sum(r["trials"] for r in done),
            "eval_errors": sum("eval_error" in r for r in group),
            "budget_cut": sum(bool(r.get("budget_cut")) for r in done),
            "recaptured": sum(bool(r.get("recaptured")) for r in done),
            "epochs_mean": mean_std([r["epochs"] for r in done if r["epochs"] is not None])[0],
            "train_minutes_mean": mean_std([r["train_minutes"] for r in done])[0],
            "best_val_nll_mean": mean_std(
                [r["best_val_nll"] for r in done if r["best_val_nll"] is not None]
            )[0],
        }
    lines = {}
    for name in BASELINES:
        entry = (baselines or {}).get("summary", {}).get(name)
        if entry:
            lines[name] = {"success_rate": entry["success_rate"], "trials": entry["trials"]}
    return {"study": study, "values": values, "baselines": lines}


def _evaluate(
    variant: Variant, metrics: dict, args, policy: str, trials: int, common: dict, scene: dict
) -> dict:
    """The variant's N2M in closed loop; its row (an ``eval_error`` row if that fails)."""
    row = {"variant": variant.name, "value": variant.value, "seed": variant.seed}
    if "train_error" in metrics:
        return row | {"train_error": metrics["train_error"]}
    checkpoint = args.output_dir / "checkpoints" / f"{variant.name}.pt"
    output = args.output_dir / "reposition" / f"{variant.name}.json"
    if not checkpoint.is_file():  # study checkpoints are not committed: a fresh clone lacks them
        summary = finished_summary(output, trials, scene, checkpoint)
        if summary is None:
            return row | {
                "eval_error": f"{checkpoint} is missing and its {trials} trials are not all in "
                f"{output}; delete {checkpoint.with_suffix('.metrics.json')} to train it again"
            }
        return row | _run_row(summary, metrics)
    try:
        result = reposition.run(
            args.task, ["n2m"], trials, reposition.DEFAULT_SEED, policy,
            checkpoint=str(checkpoint), output=output, **common,
        )  # fmt: skip
    except StopSignalError:
        raise  # the study is being stopped: not a failed evaluation (the next run resumes it)
    except UserError as e:
        return row | {"eval_error": str(e)}
    return row | _run_row(result["summary"]["n2m"], metrics)


def _finished_row(variant: Variant, args, trials: int, scene: dict, data: dict) -> dict | None:
    """A variant's row read back: its figures when its training and its trials are both
    finished, else None (it is left out until it is run)."""
    checkpoint = args.output_dir / "checkpoints" / f"{variant.name}.pt"
    metrics = load_json(checkpoint.with_suffix(".metrics.json"))
    output = args.output_dir / "reposition" / f"{variant.name}.json"
    summary = finished_summary(output, trials, scene, checkpoint)
    if metrics is None or summary is None:
        return None
    stored = load_json(checkpoint.with_suffix(".study.json")) or {}
    metrics = checked_metrics(variant.name, metrics, stored.get("data"), data)
    row = {"variant": variant.name, "value": variant.value, "seed": variant.seed}
    return row | _run_row(summary, metrics)


def _run_row(summary: dict, metrics: dict) -> dict:
    """A finished variant's row: its closed-loop `summary` (N2M's) and its training `metrics`."""
    return {
        "success_rate": summary["success_rate"],
        "successes": summary["successes"],
        "trials": summary["trials"],
        "epochs": metrics.get("epochs_done"),
        "budget_cut": budget_cut(metrics),
        "train_minutes": metrics.get("train_seconds", 0.0) / 60,
        "best_val_nll": metrics.get("best_val_nll"),
        "train_rollouts": len(metrics.get("train_rollouts", [])),
        "val_rollouts": len(metrics.get("val_rollouts", [])),
        "recaptured": bool(metrics.get("recaptured")),
    }


def run(args, command: str, study_command: str | None = None) -> dict:
    """The study: `command` is this invocation (each variant's trials record it);
    `study_command` (default: `command`) the whole study's, which results.json names."""
    trials = QUICK_TRIALS if args.quick else args.trials
    out_dir = args.output_dir
    spec = studies(args.pretrained)[args.study]
    policy = args.policy or shipped_policy(args.task)
    planned = variants(args.study, args.seeds, args.quick, args.pretrained)
    check_values(args.study, args.values, planned)
    manifest = read_manifest(args.data)
    data = fingerprint(manifest)
    for variant in planned:  # every refusal (flags, a changed earlier run) before any work
        check_stamp(variant, args, out_dir, data)
    seeds = study_seeds(args.study, args.seeds, args.quick)
    stored = (load_json(out_dir / "results.json") or {}).get("seeds", 0)
    if stored > seeds:  # its results.json would list only this run's seeds
        raise UserError(
            f"{out_dir / 'results.json'} holds {stored} seeds per value and this run plans "
            f"{seeds}; pass --seeds {stored} (or another --output_dir)"
        )
    scenes = evaluation_scenes(args.study, args.data, args.quick)
    common = {
        "workers": args.workers,
        "command": command,
        "backend": args.backend,
        "ray_address": args.ray_address,
        "scenes": scenes,
    }
    # What every column of the study is judged in: its unseen scenes, its policy.
    expected = reposition.scene_params(args.task, policy, reposition.DEFAULT_SEED, scenes=scenes)
    scene = {key: expected.get(key) for key in SCENE_KEYS}
    reuse_baselines(args.reuse, out_dir / "reposition" / "baselines.json", trials, scene)
    baselines = reposition.run(
        args.task, list(BASELINES), trials, reposition.DEFAULT_SEED, policy,
        output=out_dir / "reposition" / "baselines.json", **common,
    )  # fmt: skip
    result = {
        "command": study_command or command,
        "last_command": command,
        "study": args.study,
        "task": args.task,
        "data": str(args.data),
        "data_fingerprint": data,
        "data_commands": manifest.get("commands", []),
        "factor": spec.factor,
        "test_scenes": scenes.params(),
        "numeric": spec.numeric,
        "trials": trials,
        "seeds": seeds,
        "policy": policy,
        "train_args": args.train_args,
        "quick": args.quick,
        "planned": [v.name for v in planned],
        "runs": [],
    }
    selected = [v for v in planned if args.values is None or v.value in args.values]
    # Every finished variant is read back first, so each write of results.json holds them all
    # (a run interrupted before it reaches a later finished variant keeps its row); a
    # selected one is then judged again (resumed: nothing left to run) and its row replaced.
    # Each write reads back, too, what another run of the study (side by side, on other
    # values) has finished since, so the last write of either holds both.
    rows: dict[str, dict] = {}

    def write_results(at_start: bool = False) -> None:
        for v in planned:
            if v.name not in rows and (row := _finished_row(v, args, trials, scene, data)):
                rows[v.name] = row
        if at_start and not rows:
            return  # nothing finished yet: no results.json
        result["runs"] = [rows[v.name] for v in planned if v.name in rows]
        result["aggregate"] = aggregate(args.study, result["runs"], baselines)
        write_json(out_dir / "results.json", result)
        write_atomic(out_dir / "table.md", ("\n".join(table(result)) + "\n").encode())
        plot(result, out_dir / "success.png")

    write_results(at_start=True)  # at once: everything finished so far, before any training
    for variant in selected:
        metrics = train_variant(variant, args, out_dir, trials, scene, data)
        rows[variant.name] = _evaluate(variant, metrics, args, policy, trials, common, scene)
        write_results()
    return result


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m n2m_drake.experiments.study",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--study", required=True, choices=STUDY_NAMES)
    parser.add_argument("--task", required=True, choices=task_names())
    parser.add_argument("--data", type=Path, required=True, help="rollouts (n2m.data.collect)")
    parser.add_argument(
        "--seeds", type=positive_int, default=None,
        help=f"training seeds per value (default: {DEFAULT_SEEDS} for data_efficiency and "
        "generalization, 1 for the ablations)",
    )  # fmt: skip
    parser.add_argument("--trials", type=positive_int, default=50, help="per run")
    parser.add_argument("--values", nargs="+", help="only these values of the studied factor")
    parser.add_argument("--train_args", default="", help="n2m.train flags shared by every run")
    parser.add_argument(
        "--reuse", nargs="+", type=Path, default=[], metavar="STUDY_DIR",
        help="other studies' --output_dir: a variant of the same recipe finished there is copied",
    )  # fmt: skip
    parser.add_argument("--pretrained", help="encoder.pt for --study pretrained")
    parser.add_argument("--policy", help="default artifacts/policies/<task>/cnn.pt")
    parser.add_argument("--quick", action="store_true", help="a smoke run of seconds per step")
    add_workers_argument(parser)
    parser.add_argument("--backend", choices=BACKENDS, default="local")
    parser.add_argument("--ray_address")
    parser.add_argument("--output_dir", type=Path, required=True)
    args = parser.parse_args(argv)
    if args.ray_address and args.backend != "ray":
        parser.error("--ray_address needs --backend ray")
    if not (args.data / "manifest.json").is_file():
        raise UserError(f"--data: {args.data} has no manifest.json (an n2m.data.collect output)")
    given = [str(token) for token in (sys.argv[1:] if argv is None else argv)]
    prefix = "python -m n2m_drake.experiments.study "
    result = run(args, prefix + shlex.join(given), prefix + shlex.join(without_values(given)))
    print("\n".join(table(result)))
    return 0


if __name__ == "__main__":
    raise SystemExit(run_main(main))
