"""Success maps: success rate over a grid of base poses around the reference pose.

Example::

    python -m n2m_drake.policies.success_map --task pick --policies expert cnn \\
        --trials 3 --half_m 0.3 --step_m 0.1 --output artifacts/success_maps/pick

For each policy, every grid cell (dx, dy in the reference frame; the base faces
the target, or with ``--heading reference`` keeps the reference pose's heading — for tasks
like close_drawer whose reference poses look at the drawer from the side) is tried
``--trials`` times with distinct seeds, around each of the task's reference poses; the
scripted expert's map stands in for pure reachability. Writes ``<output>.json`` (all
numbers) and ``<output>.png`` / ``.svg`` (one heat map per policy and reference pose).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from n2m_drake.cli import (
    add_workers_argument,
    check_output_file,
    nonneg_float,
    positive_float,
    positive_int,
    run_main,
)
from n2m_drake.policies.evaluate import evaluate, make_trials, resolve_policy
from n2m_drake.runs import write_figure, write_json
from n2m_drake.tasks import make_task, task_names


def cell_rates(metrics: dict) -> dict:
    """{(reference, dx, dy): [successes, trials]} from grid evaluation metrics (cells of
    different reference poses — the modes of a task like close_drawer — are kept apart)."""
    cells: dict = {}
    for r in metrics["trials"]:
        dx, dy, _ = r["offset"]
        key = (int(r.get("reference", 0)), round(dx, 3), round(dy, 3))
        s = cells.setdefault(key, [0, 0])
        s[0] += int(r["success"])
        s[1] += 1
    return cells


def plot_maps(maps: dict, half_m: float, step_m: float, title: str, output: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = int(round(half_m / step_m))
    axis = np.arange(-n, n + 1) * step_m
    panels = []  # one per (policy, reference pose)
    for name, cells in maps.items():
        references = sorted({k[0] for k in cells})
        for ref in references:
            label = name if len(references) == 1 else f"{name}, reference {ref}"
            panels.append((label, {k[1:]: v for k, v in cells.items() if k[0] == ref}))
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 4), squeeze=False)
    for ax, (name, cells) in zip(axes[0], panels, strict=True):
        grid = np.full((len(axis), len(axis)), np.nan)
        for (dx, dy), (s, t) in cells.items():
            i = int(round(dx / step_m)) + n
            j = int(round(dy / step_m)) + n
            grid[i, j] = s / t
        # Rows: dx (toward the target is −dx … +dx away); columns: dy (lateral).
        im = ax.imshow(
            grid,
            origin="lower",
            extent=[axis[0] - step_m / 2, axis[-1] + step_m / 2] * 2,
            vmin=0,
            vmax=1,
            cmap="viridis",
        )
        ax.plot(0, 0, "r+", ms=12, mew=2)
        ax.set_title(name)
        ax.set_xlabel("dy (m, lateral)")
        if ax is axes[0][0]:
            ax.set_ylabel("dx (m, along reference heading)")
    fig.colorbar(im, ax=axes[0].tolist(), label="success rate")
    fig.suptitle(title)
    output.parent.mkdir(parents=True, exist_ok=True)
    write_figure(output.with_suffix(".png"), fig, dpi=110)
    write_figure(output.with_suffix(".svg"), fig)
    plt.close(fig)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m n2m_drake.policies.success_map",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--task", required=True, choices=task_names())
    parser.add_argument("--policies", nargs="+", default=["expert", "cnn"])
    parser.add_argument("--trials", type=positive_int, default=3, help="trials per grid cell")
    parser.add_argument("--half_m", type=nonneg_float, default=0.3)
    parser.add_argument("--step_m", type=positive_float, default=0.1)
    add_workers_argument(parser)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--heading", choices=("face_target", "reference"), default="face_target",
        help="cell yaw: facing the target, or the reference pose's own heading",
    )  # fmt: skip
    parser.add_argument("--output", type=Path, required=True, help="path stem for .json/.png")
    args = parser.parse_args(argv)
    for suffix in (".json", ".png", ".svg"):
        check_output_file(args.output.with_suffix(suffix), "--output")
    make_task(args.task)
    # Every policy's checkpoint is checked before the first map is started.
    specs = {name: resolve_policy(args.task, name) for name in args.policies}
    results, maps = {}, {}
    # Each policy's map is saved as soon as it is done, so a killed run resumes.
    partial_path = args.output.with_suffix(".partial.json")
    key = {k: str(v) for k, v in vars(args).items() if k not in ("policies", "workers")}
    if partial_path.is_file():
        saved = json.loads(partial_path.read_text())
        if saved.get("key") == key:
            results = saved["results"]
            maps = {
                n: {
                    (c.get("reference", 0), c["dx"], c["dy"]): [c["successes"], c["trials"]]
                    for c in r["cells"]
                }
                for n, r in results.items()
            }
    for name in args.policies:
        if name in results:
            print(f"{name}: resumed from {partial_path}")
            continue
        spec = specs[name]
        trials = make_trials(
            args.task,
            "grid",
            args.trials,
            args.seed,
            face_target=args.heading == "face_target",
            half_m=args.half_m,
            step_m=args.step_m,
        )
        metrics = evaluate(args.task, spec, trials, args.workers)
        cells = cell_rates(metrics)
        maps[name] = cells
        results[name] = {
            "success_rate": metrics["success_rate"],
            "cells": [
                {"reference": ref, "dx": dx, "dy": dy, "successes": s, "trials": t}
                for (ref, dx, dy), (s, t) in sorted(cells.items())
            ],
            "failure_reasons": metrics["failure_reasons"],
            "wall_time_s": metrics["wall_time_s"],
        }
        print(f"{name}: mean success over the grid {metrics['success_rate']:.2f}")
        write_json(partial_path, {"key": key, "results": results})
    if "expert" in maps:
        for name, cells in maps.items():
            if name == "expert":
                continue
            gap = sum(
                1
                for key, (s, t) in cells.items()
                if maps["expert"][key][0] / maps["expert"][key][1] >= 0.5 and s / t < 0.5
            )
            results[name]["cells_expert_ok_policy_fails"] = gap
            print(f"{name}: {gap} of {len(cells)} cells where the expert succeeds and it fails")
    command = "python -m n2m_drake.policies.success_map " + " ".join(argv or sys.argv[1:])
    write_json(
        args.output.with_suffix(".json"),
        {
            "task": args.task,
            "command": command,
            "args": vars(args) | {"output": str(args.output)},
            "maps": results,
        },
    )
    plot_maps(maps, args.half_m, args.step_m, f"{args.task}: success over base poses", args.output)
    partial_path.unlink(missing_ok=True)
    print(f"wrote {args.output.with_suffix('.png')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(run_main(main))
