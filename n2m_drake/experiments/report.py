"""Regenerates the README's results block from the JSON artifacts (no hand-typed numbers).

``python -m n2m_drake.experiments.report`` rewrites the text between
``<!-- results:begin -->`` and ``<!-- results:end -->`` in README.md from:

- ``artifacts/bench.json`` (``python -m n2m_drake.bench --output artifacts/bench.json``),
- ``artifacts/policies/<task>/<policy>_eval_reference.json`` (``policies.evaluate``),
- ``artifacts/success_maps/<task>.json`` (``policies.success_map``),
- ``artifacts/checkpoints/<task>.pt`` with its ``.metrics.json`` (``n2m.train --copy_to``)
  and ``.eval.json`` (``n2m.evaluate``),
- ``artifacts/checkpoints/ablation/<task>_<variant>.pt`` with the same files, and the
  encoders' ``artifacts/checkpoints/pretrained/<run>/metrics.json`` (``n2m.pretrain``),
- ``artifacts/reposition/<task>.json`` (``experiments.reposition``),
- ``artifacts/benchmark/<task>/results.json`` (``experiments.benchmark``),
- ``artifacts/studies/<name>/results.json`` (``experiments.study``) and
  ``artifacts/studies/<name>/evaluate/<run>.eval.json`` (``n2m.evaluate --rollouts unseen``),
- ``artifacts/sequence/<task>/<name>/`` (``run_sequence --copy_to``).

Each table names the command that produced its numbers.

``--quick --output_dir DIR`` is a smoke run of every experiment instead (for CI and for a
new setup): it collects a few expert rollouts in two scenes, runs the benchmark and every
study with ``--quick`` (seconds of training, a trial or two each) into ``DIR/artifacts/`` and
renders the results block from there into ``DIR/results.md`` (the README is left alone).
The numbers of a quick run mean nothing; that every command runs, end to end, does.
"""

from __future__ import annotations

import argparse
import importlib
import shlex
from pathlib import Path

from n2m_drake.cli import UserError, run_main
from n2m_drake.experiments.capture_shift_tables import capture_shift_table, ensemble_table
from n2m_drake.experiments.closed_loop_tables import (
    benchmark_table,
    demo_seeds_table,
    reposition_table,
    sequence_table,
)
from n2m_drake.experiments.n2m_tables import (
    load_json,
    n2m_table,
    pretraining_table,
    view_source_table,
)
from n2m_drake.experiments.study import STUDY_NAMES
from n2m_drake.experiments.study_report import studies_table
from n2m_drake.paths import REPO_ROOT

BEGIN, END = "<!-- results:begin -->", "<!-- results:end -->"

BENCH_ROWS = [
    ("sim", "realtime_rate", "pick scene, arm moving, head camera 10 Hz: sim s per wall s", 2),
    ("sim", "rollout_realtime_rate", "policy rollout as collection runs it: sim s per wall s", 2),
    ("sim", "build_time_s", "time to build the station diagram (s)", 2),
    ("render", "frame_ms", "head camera 320×240 frame: colour + depth + label (ms)", 1),
    ("render", "stitched_capture_ms", "stitched scene cloud, 4 captures (ms)", 0),
    ("augment", "views300_s", "viewpoint augmentation, 300 views of one scene (s)", 2),
    ("n2m_model", "forward_ms_median", "N2M network forward, batch 1 (ms)", 1),
    ("n2m_model", "forward_fp32_ms_median", "… the same in fp32 (ms)", 1),
    ("n2m_model", "train_samples_per_s", "N2M training step, batch 32 (samples/s)", 0),
    ("predictors", "reachability_s_mean", "reachability prediction (s)", 3),
    ("predictors", "mobipi_s_mean", "Mobi-π-style prediction (s)", 1),
    ("n2m", "inference_ms_median", "N2M inference, head-camera cloud in → free pose out (ms)", 1),
    ("n2m", "filter_ms_median", "… of which voxel + outlier filter (ms)", 1),
    ("n2m", "forward_ms_median", "… of which grouping + network (ms)", 1),
    ("n2m", "sampling_ms_median", "… of which GMM candidates (ms)", 1),
    ("n2m", "footprint_ms_median", "… of which footprint check (ms)", 1),
    ("predictors", "n2m_s_mean", "N2M prediction through the predictor interface (s)", 3),
    ("planner", "plan_ms_median", "OMPL base plan across the pick_drop room, holonomic (ms)", 1),
    ("planner", "plan_differential_ms_median", "… turn–drive–turn (ms)", 1),
]


def _yes_no(flag: bool | None) -> str:
    return "?" if flag is None else ("yes" if flag else "no")


def bench_table(bench: dict | None) -> list[str]:
    if not bench:
        return ["_No benchmark yet: run `make bench`._"]
    machine = bench.get("machine", {})
    lines = [
        f"Measured with `python -m n2m_drake.bench --output artifacts/bench.json` "
        f"({machine.get('cpu_count', '?')} cores of an {machine.get('cpu_model', '?')}, "
        f"torch CPU capability {machine.get('torch_cpu_capability', '?')}, "
        f"AVX512-BF16 {_yes_no(machine.get('avx512_bf16'))}, "
        f"AMX {_yes_no(machine.get('amx_tile'))}: N2M runs in "
        f"{machine.get('precision', '?')}; {machine.get('date', '?')}).",
        "",
        "| stage | value |",
        "|---|---|",
    ]
    for section, key, label, digits in BENCH_ROWS:
        value = bench.get(section, {}).get(key)
        if value is not None:
            lines.append(f"| {label} | {value:.{digits}f} |")
    return lines


def _eval_cell(m: dict | None) -> tuple[str, str | None]:
    if m is None:
        return "—", None
    lo, hi = m["success_rate_ci95"]
    cell = f"{m['successes']}/{m['num_trials']} ({m['success_rate']:.2f}, 95% CI {lo:.2f}–{hi:.2f})"
    return cell, f"`{m.get('command', '')}`"


def task_area_cell(policy: dict | None, expert: dict | None) -> str:
    """The policy over the task area, the expert on the same seeded poses, and how many of
    them the expert succeeds from and the policy does not."""
    if policy is None:
        return "—"
    cell = f"{policy['successes']}/{policy['num_trials']}"
    if expert is None:
        return cell
    ok = {t["seed"]: t["success"] for t in expert["trials"]}
    gap = sum(1 for t in policy["trials"] if ok.get(t["seed"]) and not t["success"])
    return f"{cell} (expert {expert['successes']}/{expert['num_trials']}; {gap} expert-only)"


def policy_table(root: Path) -> list[str]:
    """Each shipped policy at its reference pose and, where measured, at the reference in
    recoloured scenes (`policies.evaluate --random_appearance`), over the basin square
    (0.2 × 0.2 m, ±10° around the reference: `policies.evaluate --poses region:basin`) and
    over the task area (2 × 2 m, ±30°: `--poses region:task_area`, beside the expert on the
    same poses — the pose sensitivity). A policy is named by its files' prefix
    (``<name>_eval_reference.json``: ``cnn``, ``cnn_appearance``, …)."""
    rows = []
    for path in sorted((root / "artifacts" / "policies").glob("*/*_eval_reference.json")):
        name = path.name.removesuffix("_eval_reference.json")
        cells, commands = [], []
        for m in (
            load_json(path),
            load_json(path.with_name(f"{name}_eval_reference_recoloured.json")),
            load_json(path.with_name(f"{name}_eval_basin.json")),
        ):
            cell, command = _eval_cell(m)
            cells.append(cell)
            commands += [command] if command else []
        area = load_json(path.with_name(f"{name}_eval_task_area.json"))
        expert = load_json(path.with_name("expert_eval_task_area.json"))
        commands += [f"`{x['command']}`" for x in (area, expert) if x and x.get("command")]
        m = load_json(path)
        rows.append(
            f"| {m['task']} | {name} | {cells[0]} | {cells[1]} | {cells[2]} | "
            f"{task_area_cell(area, expert)} | {'; '.join(commands)} |"
        )
    if not rows:
        return ["_No policy evaluations yet._"]
    return [
        "| task | policy | success at the reference pose | at the reference, recoloured "
        "furniture | over the basin square (0.2 × 0.2 m, ±10°) | over the task area "
        "(2 × 2 m, ±30°) | commands |",
        "|---|---|---|---|---|---|---|",
        *rows,
    ]


def success_map_lines(root: Path) -> list[str]:
    lines = []
    for path in sorted((root / "artifacts" / "success_maps").glob("*.json")):
        if path.name.endswith(".partial.json"):  # a run in progress
            continue
        m = load_json(path)
        a = m["args"]
        command = m.get("command") or (
            f"python -m n2m_drake.policies.success_map --task {m['task']} --policies "
            f"{' '.join(a['policies'])} --trials {a['trials']} --half_m {a['half_m']} "
            f"--step_m {a['step_m']} --output {a['output']}"
        )
        grid = (
            f"±{a['half_m']} m at {100 * a['step_m']:.0f} cm, {a['trials']} "
            f"trial{'s' if a['trials'] != 1 else ''} per cell"
        )
        lines += [f"**{m['task']}**, {grid} — `{command}`", ""]
        lines += [
            "| policy | mean success over the grid | cells: expert succeeds, policy fails |",
            "|---|---|---|",
        ]
        for name, r in m["maps"].items():
            gap = r.get("cells_expert_ok_policy_fails", "—")
            lines.append(f"| {name} | {r['success_rate']:.2f} | {gap} of {len(r['cells'])} |")
        png = path.with_suffix(".png").relative_to(root)
        lines += ["", f"![{m['task']} success map]({png})", ""]
    return lines or ["_No success maps yet._"]


def render(root: Path = REPO_ROOT) -> str:
    lines = ["### Benchmarks", "", *bench_table(load_json(root / "artifacts" / "bench.json")), ""]
    lines += ["### Learned policies at their reference pose", "", *policy_table(root), ""]
    lines += ["### Pose sensitivity (success maps)", "", *success_map_lines(root)]
    lines += ["", "### N2M: held-out evaluation of the shipped checkpoints", "", *n2m_table(root)]
    lines += ["", "### N2M: self-supervised pretraining ablation", "", *pretraining_table(root)]
    lines += ["", "### N2M: training views, re-rendered vs simulated", "", *view_source_table(root)]
    lines += ["", "### N2M: capture shift vs training rollouts", "", *capture_shift_table(root)]
    lines += ["", "### N2M: ensembles and point draws (capture shift)", "", *ensemble_table(root)]
    lines += ["", "### Reposition, then manipulate (closed loop)", "", *reposition_table(root)]
    lines += ["", "### Benchmark: predictors × policies over seeds", "", *benchmark_table(root)]
    lines += ["", "### Studies: data efficiency, generalization, ablations", ""]
    lines += studies_table(root)
    lines += ["", "### The full job: navigate → reposition → manipulate", "", *sequence_table(root)]
    lines += ["", "### `make demo` over seeds 0–9", "", *demo_seeds_table(root)]
    return "\n".join(lines).rstrip() + "\n"


QUICK_TASK = "pick"


def quick_steps(out: Path, pretrained: str | None) -> list[tuple[str, list[str]]]:
    """The commands of a quick run into `out`, in order: (module, argv)."""
    data = out / "rollouts"
    steps = [
        ("n2m_drake.n2m.data.collect", ["--task", QUICK_TASK, "--policy", "expert",
         "--successes", "4", "--scenes", "2", "--output_dir", str(data)]),
        ("n2m_drake.experiments.benchmark", ["--task", QUICK_TASK, "--policies", "expert",
         "--predictors", "oracle", "heuristic", "stay", "--quick",
         "--output_dir", str(out / "artifacts" / "benchmark" / QUICK_TASK)]),
    ]  # fmt: skip
    for name in STUDY_NAMES:
        if name == "pretrained" and not pretrained:
            continue
        extra = ["--pretrained", pretrained] if name == "pretrained" else []
        steps.append(("n2m_drake.experiments.study", [
            "--study", name, "--task", QUICK_TASK, "--data", str(data), "--quick",
            "--workers", "1", "--output_dir", str(out / "artifacts" / "studies" / name), *extra,
        ]))  # fmt: skip
    return steps


def run_quick(out: Path, pretrained: str | None = None) -> Path:
    """Runs `quick_steps` in this process (each its module's ``main``) and renders the
    results block of `out`; returns the rendered file."""
    for module, argv in quick_steps(out, pretrained):
        print(f"[report --quick] python -m {module} {shlex.join(argv)}", flush=True)
        code = importlib.import_module(module).main(argv)
        if code:
            raise UserError(f"python -m {module} {shlex.join(argv)} exited {code}")
    path = out / "results.md"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(render(out))
    return path


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m n2m_drake.experiments.report",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--readme", type=Path, default=REPO_ROOT / "README.md")
    parser.add_argument("--check", action="store_true", help="fail if the README is out of date")
    parser.add_argument("--quick", action="store_true", help="a smoke run of every experiment")
    parser.add_argument("--output_dir", type=Path, help="where --quick writes")
    parser.add_argument("--pretrained", help="--quick: an encoder.pt for the pretrained study")
    args = parser.parse_args(argv)
    if args.quick:
        if args.output_dir is None:
            parser.error("--quick needs --output_dir")
        print(f"quick results: {run_quick(args.output_dir, args.pretrained)}")
        return 0
    text = args.readme.read_text()
    if BEGIN not in text or END not in text:
        raise UserError(f"{args.readme} has no {BEGIN} … {END} block")
    head, rest = text.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    new = f"{head}{BEGIN}\n{render()}{END}{tail}"
    if args.check:
        if new != text:
            raise SystemExit(
                "README results are out of date: run python -m n2m_drake.experiments.report"
            )
        return 0
    args.readme.write_text(new)
    print(f"updated {args.readme}")
    return 0


if __name__ == "__main__":
    raise SystemExit(run_main(main))
