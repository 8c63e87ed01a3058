"""The README's closed-loop tables, each from its JSON artifacts (see `report`): the reposition
trials, the full job's runs, the demo seeds of `make demo` and the benchmark."""

from __future__ import annotations

from pathlib import Path

from n2m_drake.experiments.n2m_tables import fmt, load_json


def reposition_table(root: Path) -> list[str]:
    """Closed-loop trials (`experiments.reposition`): the policy from each predictor's pose."""
    lines = []
    for path in sorted((root / "artifacts" / "reposition").glob("*.json")):
        m = load_json(path)  # views/ holds the training-view comparison's runs
        scenes = f" in {m['layout']}'s scenes" if m.get("layout") else ""
        commands = ", then ".join(f"`{c}`" for c in m.get("commands") or [m.get("command", "")])
        lines += [f"**{m['task']}**{scenes} ({m['policy']}) — {commands}", ""]
        oracle = m["summary"].get("oracle")
        modes = any("mode_counts" in r for r in m["summary"].values())
        lines += [
            "| predictor | successes | 95% CI | × oracle |"
            + (" poses per mode |" if modes else ""),
            "|---|---|---|---|" + ("---|" if modes else ""),
        ]
        for name, r in m["summary"].items():
            lo, hi = r["ci95"]
            ratio = (
                f"{r['successes'] / oracle['successes']:.2f}"
                if oracle and oracle["successes"]
                else "—"
            )
            row = f"| {name} | {r['successes']}/{r['trials']} | {lo:.2f}–{hi:.2f} | {ratio} |"
            if modes:
                row += f" {r.get('mode_counts', '—')} |"
            lines.append(row)
        lines.append("")
    return lines or ["_No reposition trials yet._"]


def sequence_table(root: Path) -> list[str]:
    """The full job (`run_sequence --copy_to artifacts/sequence/<task>/<name>`): per
    predictor, stage successes over the trials, where the predicted pose stood from the
    reference, the failures and the Sankey diagram of stage outcomes."""
    lines = []
    for task_dir in sorted(p for p in (root / "artifacts" / "sequence").glob("*") if p.is_dir()):
        runs = [(d, load_json(d / "metrics.json")) for d in sorted(task_dir.iterdir())]
        runs = [(d, m) for d, m in runs if m]
        if not runs:
            continue
        stages = [s["stage"] for s in runs[0][1]["summary"]["stages"]]
        lines += [
            f"**{task_dir.name}**",
            "",
            "| predictor | trials | all stages | "
            + " | ".join(f"{s}: succeeded / reached | {s}: pose → reference" for s in stages)
            + " | failures |",
            "|---|---|---|" + "---|---|" * len(stages) + "---|",
        ]
        for _, m in runs:
            summary = m["summary"]
            cells = [summary["stages"][0]["predictor"], str(summary["trials"]),
                     f"{summary['successes']}/{summary['trials']}"]  # fmt: skip
            reasons = []
            for s in summary["stages"]:
                cells.append(f"{s['successes']}/{s['reached']}")
                cells.append(
                    f"{s['reference_dist_m_median']:.2f} m, {s['reference_yaw_deg_median']:.0f}°"
                    if s.get("predicted")
                    else "—"
                )
                reasons += [f"{s['stage']}: {r} ×{n}" for r, n in s["reasons"].items()]
            lines.append(f"| {' | '.join(cells)} | {'; '.join(reasons) or 'none'} |")
        lines += ["", "Commands (trial i uses seed `seed + i`):", ""]
        lines += [f"- `{m['summary'].get('command', '')}`" for _, m in runs]
        lines += [""]
        lines += [
            f"![{task_dir.name} {d.name}]({(d / 'sankey.png').relative_to(root)})"
            for d, _ in runs
            if (d / "sankey.png").is_file()
        ]
        lines.append("")
    return lines or ["_No sequence runs yet._"]


def demo_seeds_table(root: Path, num: int = 10) -> list[str]:
    """`make demo` is ``run_sequence --task pick_drop`` with N2M and seed 0: the first `num`
    trials of the N2M run (trial i = seed i) are its runs with ``--seed 0 … num − 1``. Per
    seed and stage: how far the predicted pose stood from the stage's reference and whether
    the stage succeeded."""
    m = load_json(root / "artifacts" / "sequence" / "pick_drop" / "n2m" / "metrics.json")
    if not m:
        return ["_No N2M pick_drop run yet._"]
    trials = sorted(m["trials"], key=lambda t: t["seed"])[:num]
    stages = [s["stage"] for s in trials[0]["stages"]]
    lines = [
        "| seed | " + " | ".join(f"{s}: pose → reference | {s}" for s in stages) + " | all |",
        "|---|" + "---|---|" * len(stages) + "---|",
    ]
    for t in trials:
        cells = [str(t["seed"])]
        for s in t["stages"]:
            d = s.get("reference_dist_m")
            cells.append("—" if d is None else f"{d:.3f} m, {s['reference_yaw_deg']:.0f}°")
            cells.append(s["outcome"] if s["outcome"] != "failed" else f"failed ({s['reason']})")
        cells.append("yes" if t["success"] else "no")
        lines.append(f"| {' | '.join(cells)} |")
    first = [t["stages"][0] for t in trials]
    near = sum(1 for s in first if (s.get("reference_dist_m") or float("inf")) <= 0.10)
    lines += [
        "",
        f"{stages[0]} stage within 10 cm of its reference in {near}/{len(trials)} seeds; "
        f"all stages succeeded in {sum(t['success'] for t in trials)}/{len(trials)} "
        f"(`{m['summary'].get('command', '')}`, its trials with seeds 0–{len(trials) - 1}).",
    ]
    return lines


def _pm(mean, std, scale: float = 1.0, digits: int = 2) -> str:
    if mean is None:
        return "—"
    if std is None:  # one seed: no spread to report
        return f"{mean * scale:.{digits}f}"
    return f"{mean * scale:.{digits}f} ± {std * scale:.{digits}f}"


def _seeds_done(result: dict) -> str:
    """The seeds line: "6 seeds", or for a partial run (under way or interrupted) the seeds
    each policy has."""
    done = result.get("seeds_done")
    if done is None or result.get("complete", True):
        return f"{result['seeds']} seeds"
    counts = ", ".join(f"{p} {n}" for p, n in done.items())
    return f"Partial (rerun the command to continue): seeds done {counts} (of {result['seeds']}),"


def benchmark_result_table(result: dict) -> list[str]:
    """The Markdown table: predictors as rows, each policy's success and the prediction time."""
    agg, policies = result["aggregate"], list(result["aggregate"])
    head = ["predictor"] + [f"success, {p} (mean ± std)" for p in policies] + ["T_inference (s)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name in result["predictors"]:
        cells = [
            _pm(agg[p][name]["success_mean"], agg[p][name]["success_std"])
            + (
                f" ({agg[p][name]['trial_errors']} failed trials)"
                if agg[p][name].get("trial_errors")
                else ""
            )
            for p in policies
        ]
        t = agg[policies[0]][name]
        lines.append(
            f"| {name} | "
            + " | ".join(cells)
            + f" | {_pm(t['predict_s_mean'], t['predict_s_std'], digits=3)} |"
        )
    c = result["costs"]
    lines += [
        "",
        f"{_seeds_done(result)} × {result['trials']} trials per policy and predictor "
        f"(task {result['task']}). Build cost per policy:",
        "",
    ]
    for p, minutes in c["policy_training_min"].items():
        cost = f"- {p}: policy training {fmt(minutes, 0, ' min')}"
        n2m = c.get("n2m", {}).get(p)
        if n2m:
            rollouts = "—" if n2m["rollouts"] is None else n2m["rollouts"]
            cost += (
                f"; N2M (`{n2m['checkpoint']}`, rollouts of {n2m['rollout_policy'] or '—'}): "
                f"collection {fmt(n2m['collection_min'], 0, ' min')} ({rollouts} successes), "
                f"training {fmt(n2m['training_min'], 0, ' min')}"
            )
        lines.append(cost)
    return lines


def benchmark_table(root: Path) -> list[str]:
    """The benchmark runs (`experiments.benchmark --output_dir artifacts/benchmark/<task>`)."""
    lines = []
    for path in sorted((root / "artifacts" / "benchmark").glob("*/results.json")):
        result = load_json(path)
        lines += [f"**{result['task']}** — `{result['command']}`", ""]
        lines += [*benchmark_result_table(result), ""]
        png = path.with_name("success.png")
        if png.is_file():
            lines += [f"![{result['task']} benchmark]({png.relative_to(root)})", ""]
    return lines or ["_No benchmark runs yet._"]
