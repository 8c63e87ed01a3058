"""The table and plot of an `experiments.study` result (plain functions of its JSON)."""

from __future__ import annotations

import json
import shlex
from pathlib import Path

import numpy as np

from n2m_drake.runs import write_png


def without_values(argv: list[str]) -> list[str]:
    """`argv` less its ``--values`` option (``--values a b``, ``--values=a``): the command of
    the whole study, which a ``--values`` run is a part of (run without it, it resumes and
    trains what is left)."""
    out, skipping = [], False
    for token in argv:
        if token == "--values":
            skipping = True
        elif skipping and not token.startswith("--"):
            continue
        elif not token.startswith("--values="):
            skipping = False
            out.append(token)
    return out


def study_command(result: dict) -> str:
    """The whole study's command: results.json's, less any ``--values`` option (a file
    written before results.json stored the whole study's command may carry one)."""
    return shlex.join(without_values(shlex.split(result["command"])))


def ordered_values(result: dict) -> list[str]:
    """The study's values in the order planned (their first runs, at seed 0): its JSON is written
    with sorted keys, which would put "10" before "5"."""
    values = result["aggregate"]["values"]
    run_values = (run.get("value") for run in result.get("runs", []))
    in_runs = dict.fromkeys(v for v in run_values if v in values)
    return [*in_runs, *(v for v in values if v not in in_runs)]


def table(result: dict) -> list[str]:
    agg, factor = result["aggregate"], result["factor"]
    lines = [
        f"| {factor} | runs | closed-loop success (mean ± std over seeds) | trials | epochs | "
        "training (min) | best val NLL |",
        "|---|---|---|---|---|---|---|",
    ]
    for value in ordered_values(result):
        v = agg["values"][value]
        if v["success_mean"] is None:
            cell = "—"
        else:
            spread = f" ± {v['success_std']:.2f}" if v["success_std"] is not None else ""
            cell = f"{v['success_mean']:.2f}{spread}"
        failed = v["train_errors"] + v.get("eval_errors", 0)
        errors = f" ({failed} failed)" if failed else ""
        if v.get("budget_cut"):
            errors += f" ({v['budget_cut']} cut by the time budget)"
        if v.get("recaptured"):
            errors += f" ({v['recaptured']} trained on earlier captures of the rollouts)"
        nll = "—" if v["best_val_nll_mean"] is None else f"{v['best_val_nll_mean']:.2f}"
        ep = "—" if v["epochs_mean"] is None else f"{v['epochs_mean']:.0f}"
        minutes = "—" if v["train_minutes_mean"] is None else f"{v['train_minutes_mean']:.1f}"
        lines.append(
            f"| {value} | {v['runs']}{errors} | {cell} | {v['trials']} | {ep} | {minutes} | {nll} |"
        )
    for name, b in agg["baselines"].items():
        lines.append(f"| {name} (reference) | — | {b['success_rate']:.2f} | {b['trials']} | | | |")
    return lines


def studies_table(root: Path) -> list[str]:
    """Every finished study under ``artifacts/studies/`` (`experiments.study --output_dir`):
    its table, trials × seeds, test scenes and command, and its plot."""
    lines = []
    for path in sorted((root / "artifacts" / "studies").glob("*/results.json")):
        result = json.loads(path.read_text())
        if "aggregate" not in result:
            continue
        group = result.get("test_scenes") or {}
        scenes = ""
        if group.get("vary") == "appearance":
            scenes = f"; test scenes: layout {group['layout_seed']}, unseen colours"
        elif result["study"] == "generalization":
            scenes = "; test scenes: unseen layouts"
        done = {run.get("variant") for run in result.get("runs", [])}
        planned = result.get("planned") or []
        partial = ""
        if planned and not set(planned) <= done:
            finished = sum(name in done for name in planned)
            partial = f"; partial: {finished} of {len(planned)} runs, rerun the command to go on"
        lines += [
            f"**{result['task']}: {result['study']}** ({result['trials']} trials per run, "
            f"{result['seeds']} seed(s) per value{scenes}{partial}) — `{study_command(result)}`"
            + "".join(f"; its rollouts: `{c}`" for c in result.get("data_commands", [])[:1]),
            "",
            *table(result),
            "",
        ]
        png = path.with_name("success.png")
        if png.is_file():
            alt = f"{result['task']} {result['study']}: {png.parent.name}"
            lines += [f"![{alt}]({png.relative_to(root)})", ""]
    return lines or ["_No studies run yet._"]


def plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    agg = result["aggregate"]
    values = [v for v in ordered_values(result) if agg["values"][v]["success_mean"] is not None]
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
    write_png(path, fig)
    plt.close(fig)
