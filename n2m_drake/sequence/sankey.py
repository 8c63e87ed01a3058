"""The Sankey diagram of stage outcomes over trials (the paper's pick_drop figure).

Columns: all trials, then per stage the outcomes of the trials that reached it — ``success``
or ``failed: <mode>`` (navigate, predict, reposition, manipulate). A band's width is its
number of trials; a trial that fails a stage ends there.
"""

from __future__ import annotations

import argparse
import json
from collections import Counter
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402 (after the backend choice)
import numpy as np  # noqa: E402

from n2m_drake.cli import UserError, run_main  # noqa: E402
from n2m_drake.runs import write_png  # noqa: E402

SUCCESS_COLOR = "#4c9a2a"
FAIL_COLORS = {
    "navigate": "#d62728",
    "perceive": "#9467bd",
    "predict": "#ff7f0e",
    "reposition": "#8c564b",
    "manipulate": "#e377c2",
    None: "#7f7f7f",
}


def stage_labels(trial: dict) -> list[str]:
    """The node a trial reaches in each stage column until it fails."""
    labels = []
    for record in trial["stages"]:
        if record["outcome"] == "not_reached":
            break
        if record["outcome"] == "success":
            labels.append(f"{record['stage']}: success")
        else:
            labels.append(f"{record['stage']}: failed ({record['failed_in'] or 'sim'})")
    return labels


def sankey_counts(trials: list[dict]) -> tuple[list[Counter], Counter]:
    """(per column, Counter of node → trials) and Counter of (column, from, to) → trials."""
    columns: list[Counter] = [Counter({"trials": len(trials)})]
    links: Counter = Counter()
    for trial in trials:
        path = ["trials", *stage_labels(trial)]
        for c, node in enumerate(path[1:], start=1):
            while len(columns) <= c:
                columns.append(Counter())
            columns[c][node] += 1
            links[(c - 1, path[c - 1], node)] += 1
    return columns, links


def _color(node: str) -> str:
    if node.endswith("success") or node.startswith("trials"):
        return SUCCESS_COLOR
    mode = node.rsplit("(", 1)[-1].rstrip(")")
    return FAIL_COLORS.get(mode, FAIL_COLORS[None])


def plot_sankey(trials: list[dict], path, title: str = "") -> None:
    """Draws the stage-outcome Sankey of `trials` into `path` (PNG, or any matplotlib format)."""
    columns, links = sankey_counts(trials)
    n = max(len(trials), 1)
    gap = 0.04 * n
    fig, ax = plt.subplots(figsize=(2.8 * len(columns) + 1.5, 4.5))
    spans = {}  # (column, node) -> [bottom, top], filled top-down
    for c, counter in enumerate(columns):
        # Successes on top, then the failures in mode order.
        order = sorted(counter, key=lambda s: (not s.endswith("success"), s))
        y = 0.0
        for node in order:
            h = counter[node]
            spans[(c, node)] = [y, y + h]
            ax.add_patch(plt.Rectangle((c - 0.04, y), 0.08, h, color=_color(node), zorder=3))
            ax.text(c + 0.06, y + h / 2, f"{node} ({h})", va="center", fontsize=8, zorder=4)
            y += h + gap
    out_cursor = {key: span[0] for key, span in spans.items()}
    in_cursor = dict(out_cursor)
    s = np.linspace(0.0, 1.0, 50)
    smooth = 3 * s**2 - 2 * s**3
    # Leave each node in the order of the nodes the bands go to, so that bands do not cross.
    by_target = sorted(links.items(), key=lambda kv: (kv[0][0], spans[(kv[0][0] + 1, kv[0][2])][0]))
    for (c, src, dst), count in by_target:
        y0 = out_cursor[(c, src)]
        y1 = in_cursor[(c + 1, dst)]
        out_cursor[(c, src)] += count
        in_cursor[(c + 1, dst)] += count
        x = c + 0.04 + s * 0.92
        lower = y0 + (y1 - y0) * smooth
        ax.fill_between(x, lower, lower + count, color=_color(dst), alpha=0.35, lw=0)
    ax.set_xlim(-0.3, len(columns) - 0.2)
    ax.set_ylim(-gap, n + gap * (max(len(c) for c in columns) + 1))
    ax.invert_yaxis()
    ax.axis("off")
    ax.set_title(title or f"stage outcomes over {len(trials)} trials", fontsize=10)
    fig.tight_layout()
    write_png(path, fig)
    plt.close(fig)


def main(argv=None) -> int:
    """``python -m n2m_drake.sequence.sankey RUN_DIR…``: redraws each run directory's
    ``sankey.png`` from its ``metrics.json`` (e.g. after a change to the drawing)."""
    parser = argparse.ArgumentParser(prog="python -m n2m_drake.sequence.sankey")
    parser.add_argument("run_dirs", nargs="+", type=Path)
    args = parser.parse_args(argv)
    for run_dir in args.run_dirs:
        if not (run_dir / "metrics.json").is_file():
            raise UserError(f"{run_dir}: no metrics.json (not a run_sequence run directory)")
        metrics = json.loads((run_dir / "metrics.json").read_text())
        summary = metrics["summary"]
        label = "+".join(dict.fromkeys(s["predictor"] for s in summary["stages"]))
        task = summary.get("task", "_".join(s["stage"] for s in summary["stages"]))
        plot_sankey(metrics["trials"], run_dir / "sankey.png", title=f"{task}, {label}")
        print(f"redrew {run_dir / 'sankey.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(run_main(main))
