"""N2M studies in closed loop: data efficiency (the paper's Q2) and the ablations.

    python -m n2m_drake.experiments.study --study data_efficiency --task pick \\
        --data outputs/n2m_rollouts/pick_v2 --seeds 3 --trials 50 \\
        --train_args "--epochs 30 --crop_radius_m 3.5 --crop_min_height_m 0.03" \\
        --output_dir artifacts/studies/pick_data_efficiency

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
=================  ==========================================================================

Every variant is trained (``n2m.train``, one subprocess at a time, its log beside it; the flags
of ``--train_args`` are shared by all, a variant's own flags come last) and then judged where it
counts: `experiments.reposition` with N2M alone from the variant's checkpoint, ``--trials``
unseen scenes (base seed 1000, the same scenes for every variant). The Oracle and Reachability
run once on those scenes, as the reference lines. Nothing is redone: a finished training (its
``checkpoints/<variant>.metrics.json``) is kept, an interrupted one resumes (``--resume`` of its
run directory), and the reposition outputs resume trial by trial. A training that fails is
recorded (``train_error``, the log's last line) and retried by the next run; the study goes
on. Writes ``results.json`` (atomic), ``table.md`` and ``success.png`` (success per value,
mean ± std over seeds, Oracle and Reachability as lines). ``--quick``: the first two values,
one seed, a debug training of seconds (``n2m.train --debug``) and one trial each (CI).
"""

from __future__ import annotations

import argparse
import io
import shlex
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from n2m_drake.backends import BACKENDS
from n2m_drake.cli import UserError, positive_int, run_main
from n2m_drake.experiments import reposition
from n2m_drake.experiments.n2m_tables import load_json
from n2m_drake.paths import shipped_policy
from n2m_drake.runs import write_atomic, write_json
from n2m_drake.tasks import task_names

QUICK_TRIALS = 1
BASELINES = ("oracle", "reachability")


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
    }  # fmt: skip


STUDY_NAMES = tuple(_studies(None))


def variants(study: str, seeds: int, quick: bool, pretrained: str | None = None) -> list[Variant]:
    """The study's training runs, in order (value-major, then seed)."""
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
        for value in values
        for k in seed_list
    ]


def _run_dirs(train_dir: Path) -> list[Path]:
    """Resumable run directories under a variant's training folder, newest last."""
    runs = [c.parent for c in train_dir.glob("*/*/checkpoint_last.pt")]
    return sorted(runs, key=lambda p: p.stat().st_mtime)


def train_variant(variant: Variant, args, out_dir: Path) -> dict:
    """Trains (or resumes) one variant; its checkpoint's metrics, or ``{"train_error": …}``."""
    checkpoint = out_dir / "checkpoints" / f"{variant.name}.pt"
    metrics_path = checkpoint.with_suffix(".metrics.json")
    metrics = load_json(metrics_path)
    if metrics is not None:
        return metrics
    train_dir = out_dir / "train" / variant.name
    log = out_dir / "train" / f"{variant.name}.log"
    runs = _run_dirs(train_dir)
    cmd = [sys.executable, "-m", "n2m_drake.n2m.train"]
    if runs:
        cmd += ["--resume", str(runs[-1])]
    else:
        cmd += ["--task", args.task, "--data", str(args.data), "--output_dir", str(train_dir)]
        cmd += shlex.split(args.train_args) + list(variant.train_args)
        if args.quick:
            cmd.append("--debug")
    cmd += ["--no_progress", "--copy_to", str(checkpoint)]
    log.parent.mkdir(parents=True, exist_ok=True)
    print(f"[study] train {variant.name}: {shlex.join(cmd[1:])}", flush=True)
    with open(log, "a") as f:
        f.write("+ " + shlex.join(cmd) + "\n")
        f.flush()
        code = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, check=False).returncode
    metrics = load_json(metrics_path)
    if code != 0 or metrics is None:
        lines = [line for line in log.read_text().splitlines() if line.strip()]
        return {"train_error": f"exit {code}: {lines[-1] if lines else 'no output'}"}
    return metrics


def _mean_std(values: list[float]) -> tuple[float | None, float | None]:
    if not values:
        return None, None
    return float(np.mean(values)), (float(np.std(values, ddof=1)) if len(values) > 1 else None)


def aggregate(study: str, rows: list[dict], baselines: dict | None) -> dict:
    """Per value: the closed-loop success rate of each seed's run, mean ± std over seeds, the
    training epochs / minutes / best validation NLL means; the baselines' rates."""
    by_value: dict[str, list[dict]] = {}
    for row in rows:
        by_value.setdefault(row["value"], []).append(row)
    values = {}
    for value, group in by_value.items():
        done = [r for r in group if r.get("success_rate") is not None]
        mean, std = _mean_std([r["success_rate"] for r in done])
        values[value] = {
            "success_rate_per_seed": [r["success_rate"] for r in done],
            "success_mean": mean,
            "success_std": std,
            "runs": len(done),
            "train_errors": sum("train_error" in r for r in group),
            "trials": sum(r["trials"] for r in done),
            "epochs_mean": _mean_std([r["epochs"] for r in done])[0],
            "train_minutes_mean": _mean_std([r["train_minutes"] for r in done])[0],
            "best_val_nll_mean": _mean_std(
                [r["best_val_nll"] for r in done if r["best_val_nll"] is not None]
            )[0],
        }
    lines = {}
    for name in BASELINES:
        entry = (baselines or {}).get("summary", {}).get(name)
        if entry:
            lines[name] = {"success_rate": entry["success_rate"], "trials": entry["trials"]}
    return {"study": study, "values": values, "baselines": lines}


def table(result: dict) -> list[str]:
    agg, factor = result["aggregate"], result["factor"]
    lines = [
        f"| {factor} | runs | closed-loop success (mean ± std over seeds) | trials | epochs | "
        "training (min) | best val NLL |",
        "|---|---|---|---|---|---|---|",
    ]
    for value, v in agg["values"].items():
        if v["success_mean"] is None:
            cell = "—"
        else:
            spread = f" ± {v['success_std']:.2f}" if v["success_std"] is not None else ""
            cell = f"{v['success_mean']:.2f}{spread}"
        errors = f" ({v['train_errors']} failed)" if v["train_errors"] else ""
        nll = "—" if v["best_val_nll_mean"] is None else f"{v['best_val_nll_mean']:.2f}"
        ep = "—" if v["epochs_mean"] is None else f"{v['epochs_mean']:.0f}"
        minutes = "—" if v["train_minutes_mean"] is None else f"{v['train_minutes_mean']:.1f}"
        lines.append(
            f"| {value} | {v['runs']}{errors} | {cell} | {v['trials']} | {ep} | {minutes} | {nll} |"
        )
    for name, b in agg["baselines"].items():
        lines.append(f"| {name} (reference) | — | {b['success_rate']:.2f} | {b['trials']} | | | |")
    return lines


def plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    agg = result["aggregate"]
    values = [v for v, e in agg["values"].items() if e["success_mean"] is not None]
    fig, ax = plt.subplots(figsize=(4.8, 3.2))
    if result["numeric"]:
        x = np.array([float(v) for v in values])
        x_plot = np.where(x > 0, x, 0.5 * x[x > 0].min() if (x > 0).any() else 1.0)
        ax.set_xscale("log")
        ax.set_xticks(x_plot, values)
        ax.minorticks_off()
    else:
        x_plot = np.arange(len(values))
        ax.set_xticks(x_plot, values)
    means = [agg["values"][v]["success_mean"] for v in values]
    stds = [agg["values"][v]["success_std"] or 0.0 for v in values]
    ax.errorbar(x_plot, means, yerr=stds, marker="o", capsize=3, label="N2M")
    for name, b in agg["baselines"].items():
        ax.axhline(b["success_rate"], ls="--", lw=1, color={"oracle": "k"}.get(name, "C3"),
                   label=name)  # fmt: skip
    ax.set_ylim(0, 1.05)
    ax.set_xlabel(result["factor"])
    ax.set_ylabel("closed-loop success")
    ax.set_title(f"{result['task']}: {result['study']}, {result['trials']} trials per run")
    ax.legend(fontsize=8)
    fig.tight_layout()
    png = io.BytesIO()
    fig.savefig(png, format="png", dpi=120)
    plt.close(fig)
    write_atomic(path, png.getvalue())


def run(args, command: str) -> dict:
    trials = QUICK_TRIALS if args.quick else args.trials
    out_dir = args.output_dir
    spec = _studies(args.pretrained)[args.study]
    policy = args.policy or shipped_policy(args.task)
    planned = variants(args.study, args.seeds, args.quick, args.pretrained)
    common = {
        "workers": args.workers,
        "command": command,
        "backend": args.backend,
        "ray_address": args.ray_address,
    }
    rows = []
    for variant in planned:
        metrics = train_variant(variant, args, out_dir)
        row = {"variant": variant.name, "value": variant.value, "seed": variant.seed}
        if "train_error" in metrics:
            rows.append(row | {"train_error": metrics["train_error"]})
            continue
        checkpoint = out_dir / "checkpoints" / f"{variant.name}.pt"
        trial_result = reposition.run(
            args.task, ["n2m"], trials, reposition.DEFAULT_SEED, policy,
            checkpoint=str(checkpoint),
            output=out_dir / "reposition" / f"{variant.name}.json", **common,
        )  # fmt: skip
        summary = trial_result["summary"]["n2m"]
        rows.append(
            row
            | {
                "success_rate": summary["success_rate"],
                "successes": summary["successes"],
                "trials": summary["trials"],
                "epochs": metrics.get("epochs_done"),
                "train_minutes": metrics.get("train_seconds", 0.0) / 60,
                "best_val_nll": metrics.get("best_val_nll"),
                "train_rollouts": len(metrics.get("train_rollouts", [])),
                "val_rollouts": len(metrics.get("val_rollouts", [])),
            }
        )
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
        "numeric": spec.numeric,
        "trials": trials,
        "seeds": 1 if args.quick or not spec.seeded else args.seeds,
        "policy": policy,
        "train_args": args.train_args,
        "quick": args.quick,
        "runs": rows,
        "aggregate": aggregate(args.study, rows, baselines),
    }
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
    parser.add_argument("--train_args", default="", help="n2m.train flags shared by every run")
    parser.add_argument("--pretrained", help="encoder.pt for --study pretrained")
    parser.add_argument("--policy", help="default artifacts/policies/<task>/cnn.pt")
    parser.add_argument("--quick", action="store_true", help="a smoke run of seconds per step")
    parser.add_argument("--workers", type=positive_int, default=2)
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
