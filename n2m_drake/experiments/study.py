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
``results.json`` (atomic) is rewritten after every variant; ``table.md`` and ``success.png``
(success per value, mean ± std over seeds, Oracle and Reachability as lines) at the end.
``--values`` trains only the values named (in the study's order; e.g. ``--values 0 100`` for
the two ends of a long ablation first); variants of other values whose training already
finished stay in the results. ``--quick``: the first two values, one seed, a training of a few
steps and one trial each (CI).
"""

from __future__ import annotations

import argparse
import shlex
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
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
from n2m_drake.experiments.study_report import plot, table
from n2m_drake.n2m.train_config import budget_minutes
from n2m_drake.n2m.train_config import parse_args as parse_train_args
from n2m_drake.paths import shipped_policy
from n2m_drake.runs import write_atomic, write_json
from n2m_drake.scene import SceneGroup
from n2m_drake.tasks import task_names

QUICK_TRIALS = 1
# A training of a few steps; the variant's own flags come after these and win.
QUICK_TRAIN_ARGS = ("--epochs", "2", "--batch_size", "4", "--items_per_epoch", "8",
                    "--max_val_items", "8", "--num_workers", "0", "--max_minutes", "5")  # fmt: skip
BASELINES = ("oracle", "reachability")
# n2m.train flags the study sets itself: not accepted in --train_args.
RESERVED_FLAGS = {
    "--task", "--data", "--output_dir", "--copy_to", "--resume", "--debug", "--seed", "--cache_dir"
}  # fmt: skip


@dataclass(frozen=True)
class Variant:
    """One training run of a study: its value of the studied factor and its own flags."""

    name: str
    value: str
    seed: int
    train_args: tuple[str, ...]


@dataclass(frozen=True)
class Study:
    factor: str  # the axis label
    values: tuple[str, ...]
    flags: dict  # value -> n2m.train flags
    numeric: bool = False  # values on a log axis (counts)
    seeded: bool = False  # one run per --seeds (else one)


def _studies(pretrained: str | None) -> dict[str, Study]:
    counts = ("5", "10", "20", "40", "70")
    views = ("0", "10", "30", "100", "300", "1000")
    encoders = ("point_bert", "pointnet", "pointnet2_ssg")
    scenes = ("1", "2", "3", "4", "5")
    return {
        "data_efficiency": Study(
            "successful rollouts", counts, {n: ("--max_rollouts", n) for n in counts},
            numeric=True, seeded=True,
        ),
        "viewpoints": Study(
            "candidate viewpoints M", views, {m: ("--num_viewpoints", m) for m in views},
            numeric=True,
        ),
        "view_source": Study(
            "training views", ("stitched", "simulator"),
            {v: ("--view_source", v) for v in ("stitched", "simulator")},
        ),
        "positional": Study(
            "positional augmentation", ("on", "off"),
            {"on": (), "off": ("--rotation_deg", "0", "--translation_m", "0")},
        ),
        "encoder": Study("encoder", encoders, {e: ("--encoder", e) for e in encoders}),
        "pretrained": Study(
            "encoder initialisation", ("pretrained", "random"),
            {"pretrained": ("--pretrained", pretrained or ""), "random": ()},
        ),
        "generalization": Study(
            "training scenes", scenes, {n: ("--max_scenes", n) for n in scenes},
            numeric=True, seeded=True,
        ),
    }  # fmt: skip


STUDY_NAMES = tuple(_studies(None))


def variants(study: str, seeds: int, quick: bool, pretrained: str | None = None) -> list[Variant]:
    """The study's training runs, in order: every value with seed 0, then every value with
    seed 1, … (an interrupted study has a whole curve at the first seeds, not a few values at
    every seed)."""
    spec = _studies(pretrained)[study]
    if study == "pretrained" and not pretrained:
        raise UserError("--study pretrained needs --pretrained ENCODER.pt (from n2m.pretrain)")
    values = spec.values[:2] if quick else spec.values
    seed_list = range(1 if quick or not spec.seeded else seeds)
    return [
        Variant(
            f"{study}_{value}" + (f"_s{k}" if spec.seeded else ""),
            value,
            k,
            (*spec.flags[value], "--seed", str(k)),
        )
        for k in seed_list
        for value in values
    ]


def selected(variant: Variant, values: list[str] | None, out_dir: Path) -> bool:
    """Whether this run trains and judges `variant`: every variant without ``--values``; else
    those of the values named, and those of other values whose training already finished
    (their figures stay in the results)."""
    if values is None or variant.value in values:
        return True
    return (out_dir / "checkpoints" / f"{variant.name}.metrics.json").is_file()


def check_values(study: str, values: list[str] | None) -> None:
    """Refuses a ``--values`` entry that is not one of the study's values."""
    known = _studies(None)[study].values
    unknown = [v for v in values or () if v not in known]
    if unknown:
        raise UserError(
            f"--values: {', '.join(unknown)} not among --study {study}'s values "
            f"({', '.join(known)})"
        )


def evaluation_scenes(study: str, data: Path, quick: bool) -> SceneGroup:
    """The scene group of the study's test scenes: for ``generalization``, the collection's
    own group (what it varies, its fixed layout), every trial its own scene; else the
    default (every trial its own layout). Refuses a collection with too few scenes."""
    if study != "generalization":
        return SceneGroup()
    group = (load_json(data / "manifest.json") or {}).get("collect", {}).get("scenes", {})
    needed = int(_studies(None)[study].values[1 if quick else -1])
    if group.get("count", 0) < needed:
        raise UserError(
            f"--data: {data} is not a collection of >= {needed} scenes (the generalization "
            f"study needs n2m.data.collect --scenes {needed}); its scenes: {group or 'none'}"
        )
    return SceneGroup(group["vary"], group.get("layout_seed"))


def shared_train_args(text: str, study: str) -> list[str]:
    """``--train_args`` as a list; a flag the study sets itself (or varies) is refused."""
    try:
        argv = shlex.split(text)
    except ValueError as e:
        raise UserError(f"--train_args {text!r}: {e}") from None
    varied = {flag for flags in _studies(None)[study].flags.values() for flag in flags[::2]}
    clash = sorted({a.split("=", 1)[0] for a in argv} & (RESERVED_FLAGS | varied))
    if clash:
        raise UserError(f"--train_args: {', '.join(clash)} is set by the study itself")
    return argv


def train_argv(variant: Variant, args, train_dir: Path) -> list[str]:
    """The n2m.train flags of a fresh run of `variant` (its own flags last, so they win)."""
    argv = ["--task", args.task, "--data", str(args.data), "--output_dir", str(train_dir)]
    if args.quick:
        argv += QUICK_TRAIN_ARGS
    return argv + shared_train_args(args.train_args, args.study) + list(variant.train_args)


def _timeout_s(argv: list[str]) -> float | None:
    """Twice the run's time budget + 15 min (None: the run has no budget); flags n2m.train
    would refuse are a UserError here, before any work."""
    try:
        budget = budget_minutes(parse_train_args(argv).max_minutes)
    except SystemExit:
        raise UserError(f"n2m.train refuses {shlex.join(argv)} (its message above)") from None
    return None if budget is None else 60.0 * (2 * budget + 15)


def _run_dirs(train_dir: Path) -> list[Path]:
    """Resumable run directories (a last checkpoint and its metrics), newest last."""
    runs = [c.parent for c in train_dir.glob("*/*/checkpoint_last.pt")]
    runs = [r for r in runs if (r / "metrics.json").is_file()]
    return sorted(runs, key=lambda p: p.stat().st_mtime)


def train_variant(variant: Variant, args, out_dir: Path) -> dict:
    """Trains (or resumes) one variant; its checkpoint's metrics, or ``{"train_error": …}``."""
    checkpoint = out_dir / "checkpoints" / f"{variant.name}.pt"
    train_dir = out_dir / "train" / variant.name
    fresh = train_argv(variant, args, train_dir)
    stamp = checkpoint.with_suffix(".study.json")
    stored = load_json(stamp)
    if stored is not None and stored.get("train_argv") != fresh:
        raise UserError(
            f"--output_dir {out_dir}: {variant.name} was trained with other flags "
            f"({shlex.join(stored.get('train_argv', []))}); use another --output_dir"
        )
    metrics = load_json(checkpoint.with_suffix(".metrics.json"))
    if metrics is not None:
        return metrics
    write_json(stamp, {"train_argv": fresh})
    runs = _run_dirs(train_dir)
    argv = ["--resume", str(runs[-1])] if runs else fresh
    # One view cache for the study: its variants train on the same rollouts, and those with
    # the same seed and view settings share entries (exact: no result depends on it).
    cache = out_dir / "viewpoint_cache"
    cmd = [sys.executable, "-m", "n2m_drake.n2m.train", *argv, "--no_progress",
           "--copy_to", str(checkpoint), "--cache_dir", str(cache)]  # fmt: skip
    log = out_dir / "train" / f"{variant.name}.log"
    log.parent.mkdir(parents=True, exist_ok=True)
    print(f"[study] train {variant.name}: {shlex.join(cmd[1:])}", flush=True)
    timeout = _timeout_s(fresh)
    with open(log, "a") as f:
        f.write("+ " + shlex.join(cmd) + "\n")
        f.flush()
        try:
            code = subprocess.run(
                cmd, stdout=f, stderr=subprocess.STDOUT, check=False, timeout=timeout
            ).returncode
        except subprocess.TimeoutExpired:
            f.write(f"timed out after {timeout / 60:.0f} min\n")
            code = "timeout"
    signum = _stop_signal(code)
    if signum is not None:  # stopped (the study's group or the training itself): resumable
        raise StopSignalError(
            signum, f"{variant.name}'s training was stopped by a signal; the same command resumes"
        )
    metrics = load_json(checkpoint.with_suffix(".metrics.json"))
    if code != 0 or metrics is None:
        if runs:  # a run that does not resume is set aside: the next study run starts afresh
            runs[-1].rename(runs[-1].with_name(f"{runs[-1].name}.failed-{time.time_ns()}"))
        lines = [line for line in log.read_text().splitlines() if line.strip()]
        return {"train_error": f"exit {code}: {lines[-1] if lines else 'no output'}"}
    return metrics


def _stop_signal(code) -> int | None:
    """The stop signal (SIGTERM / SIGINT) a training's exit status says it was stopped by:
    n2m.train exits with 128 + the signal (`cli.run_main`), a process killed outright with
    minus the signal; None for any other status (a failure or success)."""
    if not isinstance(code, int):
        return None
    for signum in (signal.SIGTERM, signal.SIGINT):
        if code in (128 + signum, -signum):
            return int(signum)
    return None


def budget_cut(metrics: dict) -> bool | None:
    """Whether the time budget (``--max_minutes``) stopped the variant's training before the
    epochs it asked for (its result then depends on the machine's load); None when its metrics
    predate the record (``requested_epochs``)."""
    requested = metrics.get("requested_epochs")
    if requested is None:
        return None
    return metrics.get("epochs_done", 0) < requested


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


def _evaluate(variant: Variant, metrics: dict, args, policy: str, trials: int, common) -> dict:
    """The variant's N2M in closed loop; its row (an ``eval_error`` row if that fails)."""
    row = {"variant": variant.name, "value": variant.value, "seed": variant.seed}
    if "train_error" in metrics:
        return row | {"train_error": metrics["train_error"]}
    checkpoint = args.output_dir / "checkpoints" / f"{variant.name}.pt"
    try:
        result = reposition.run(
            args.task, ["n2m"], trials, reposition.DEFAULT_SEED, policy,
            checkpoint=str(checkpoint),
            output=args.output_dir / "reposition" / f"{variant.name}.json", **common,
        )  # fmt: skip
    except StopSignalError:
        raise  # the study is being stopped: not a failed evaluation (the next run resumes it)
    except UserError as e:
        return row | {"eval_error": str(e)}
    summary = result["summary"]["n2m"]
    return row | {
        "success_rate": summary["success_rate"],
        "successes": summary["successes"],
        "trials": summary["trials"],
        "epochs": metrics.get("epochs_done"),
        "budget_cut": budget_cut(metrics),
        "train_minutes": metrics.get("train_seconds", 0.0) / 60,
        "best_val_nll": metrics.get("best_val_nll"),
        "train_rollouts": len(metrics.get("train_rollouts", [])),
        "val_rollouts": len(metrics.get("val_rollouts", [])),
    }


def run(args, command: str) -> dict:
    trials = QUICK_TRIALS if args.quick else args.trials
    out_dir = args.output_dir
    spec = _studies(args.pretrained)[args.study]
    policy = args.policy or shipped_policy(args.task)
    planned = variants(args.study, args.seeds, args.quick, args.pretrained)
    check_values(args.study, args.values)
    for variant in planned:  # every refusal (flags, a changed earlier run) before any work
        _timeout_s(train_argv(variant, args, out_dir / "train" / variant.name))
    scenes = evaluation_scenes(args.study, args.data, args.quick)
    common = {
        "workers": args.workers,
        "command": command,
        "backend": args.backend,
        "ray_address": args.ray_address,
        "scenes": scenes,
    }
    baselines = reposition.run(
        args.task, list(BASELINES), trials, reposition.DEFAULT_SEED, policy,
        output=out_dir / "reposition" / "baselines.json", **common,
    )  # fmt: skip
    result = {
        "command": command,
        "study": args.study,
        "task": args.task,
        "data": str(args.data),
        "factor": spec.factor,
        "test_scenes": scenes.params(),
        "numeric": spec.numeric,
        "trials": trials,
        "seeds": 1 if args.quick or not spec.seeded else args.seeds,
        "policy": policy,
        "train_args": args.train_args,
        "quick": args.quick,
        "planned": [v.name for v in planned],
        "runs": [],
    }
    for variant in planned:
        if not selected(variant, args.values, out_dir):
            continue
        metrics = train_variant(variant, args, out_dir)
        result["runs"].append(_evaluate(variant, metrics, args, policy, trials, common))
        result["aggregate"] = aggregate(args.study, result["runs"], baselines)
        write_json(out_dir / "results.json", result)
    write_atomic(out_dir / "table.md", ("\n".join(table(result)) + "\n").encode())
    plot(result, out_dir / "success.png")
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
    parser.add_argument("--seeds", type=positive_int, default=3, help="per value, seeded studies")
    parser.add_argument("--trials", type=positive_int, default=50, help="per run")
    parser.add_argument("--values", nargs="+", help="only these values of the studied factor")
    parser.add_argument("--train_args", default="", help="n2m.train flags shared by every run")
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
    given = sys.argv[1:] if argv is None else argv
    result = run(args, "python -m n2m_drake.experiments.study " + shlex.join(map(str, given)))
    print("\n".join(table(result)))
    return 0


if __name__ == "__main__":
    raise SystemExit(run_main(main))
