"""The paper's benchmark (its Table 1, Q4): every predictor with every policy, over seeds.

    python -m n2m_drake.experiments.benchmark --task close_drawer --policies cnn transformer \\
        --predictors oracle reachability mobipi n2m heuristic stay --seeds 6 --trials 50 \\
        --output_dir artifacts/benchmark/close_drawer

Seed k (k = 0 … ``--seeds`` − 1) is one `experiments.reposition` run of ``--trials`` trials
with base seed ``1000 + k``: its own scenes, none used in training (collections use base seeds
below 1000). Run (policy, k) lands in ``<output_dir>/runs/<policy>_seed<k>.json`` and resumes
trial by trial, so an interrupted benchmark reruns with the same command and redoes nothing
finished; seeds run in turn for every policy (seed 0 of each, then seed 1, …) and
``results.json`` / ``table.md`` are rewritten after each run, with ``seeds_done`` per policy
and ``complete`` false until all are in. A policy is a name (``cnn`` →
``artifacts/policies/<task>/cnn.pt``) or a checkpoint path; ``--backend ray`` runs the trials
on a Ray cluster (`n2m_drake.backends`). N2M learns one policy's preference, so with each
policy it predicts from the checkpoint trained on that policy's rollouts
(`paths.shipped_n2m_checkpoint`: ``<task>.pt`` for the CNN, ``<task>_<policy>.pt`` for
another; a missing one is refused before any trial), unless ``--checkpoint`` names one for all.

The aggregation (`aggregate`), per policy and predictor: the success rate's mean ± sample
standard deviation over the seeds, and the prediction time's mean ± standard deviation over
every trial — the paper's S_DP / S_BC and T_inference columns. Beside them, what each method
cost to build, from the artifacts: N2M's rollout collection and training minutes (its
checkpoint's metrics and rollout manifest), each policy's training minutes. The paper's
T_human (an operator's time to find a pose by hand) has no counterpart here: the Heuristic is
the rule a person would apply. Writes ``results.json`` (atomic), ``table.md`` and
``success.png``; ``--quick`` runs 2 seeds × 2 trials (CI).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from n2m_drake.backends import BACKENDS
from n2m_drake.cli import UserError, add_workers_argument, positive_int, run_main
from n2m_drake.experiments import reposition
from n2m_drake.experiments.closed_loop_tables import benchmark_result_table
from n2m_drake.experiments.n2m_tables import load_json
from n2m_drake.paths import repo_path, shipped_n2m_checkpoint, shipped_policy
from n2m_drake.runs import write_atomic, write_json, write_png
from n2m_drake.tasks import task_names

QUICK_SEEDS, QUICK_TRIALS = 2, 2


def policy_path(task: str, policy: str) -> str:
    """A policy name's shipped checkpoint (``cnn`` → artifacts/policies/<task>/cnn.pt), or the
    path itself; ``expert`` stays the scripted expert."""
    if policy == "expert" or policy.endswith(".pt"):
        return policy
    return shipped_policy(task, policy)


def policy_label(policy: str) -> str:
    return Path(policy).stem if policy.endswith(".pt") else policy


def mean_std(values) -> tuple[float | None, float | None]:
    """Mean and sample standard deviation; the spread of a single value is None, not 0."""
    values = [float(v) for v in values]
    if not values:
        return None, None
    std = float(np.std(values, ddof=1)) if len(values) > 1 else None
    return float(np.mean(values)), std


def aggregate(runs: dict[str, list[dict]], predictors) -> dict:
    """``runs[policy]``: the reposition results, one per seed → per policy, per predictor: the
    per-seed success rates, their mean ± std, trials in all, and the prediction time
    (seconds) mean ± std over every trial that predicted."""
    out = {}
    for policy, results in runs.items():
        out[policy] = {}
        for name in predictors:
            rates = [r["summary"][name]["success_rate"] for r in results]
            times = [
                t[name]["predict_s"]
                for r in results
                for t in r["trials"]
                if t[name].get("predict_s") is not None
            ]
            mean, std = mean_std(rates)
            t_mean, t_std = mean_std(times)
            out[policy][name] = {
                "success_rate_per_seed": rates,
                "success_mean": mean,
                "success_std": std,
                "seeds": len(results),
                "trials": sum(r["summary"][name]["trials"] for r in results),
                "trial_errors": sum(r["summary"][name].get("trial_errors", 0) for r in results),
                "predict_s_mean": t_mean,
                "predict_s_std": t_std,
            }
    return out


def n2m_checkpoint(task: str, policy: str, override: str | None = None) -> str:
    """The N2M checkpoint judged with `policy`: `override` (``--checkpoint``, for every policy)
    or the one shipped for that policy (`shipped_n2m_checkpoint`: trained on its rollouts)."""
    return override or shipped_n2m_checkpoint(task, policy_label(policy))


def n2m_costs(checkpoint: str) -> dict:
    """Minutes N2M's checkpoint cost to build: collecting its rollouts (the manifest of its
    training data) and training; None where not recorded."""
    ckpt = repo_path(checkpoint)
    metrics = load_json(ckpt.with_suffix(".metrics.json")) or {}
    config = load_json(ckpt.with_suffix(".config.json")) or {}
    data = config.get("data")
    manifest = load_json(repo_path(data) / "manifest.json") if data else None
    collect_s = (manifest or {}).get("stats", {}).get("wall_time_s")
    return {
        "checkpoint": checkpoint,
        "collection_min": None if collect_s is None else collect_s / 60,
        "rollouts": (manifest or {}).get("stats", {}).get("successes"),
        "rollout_policy": (manifest or {}).get("policy"),
        "training_min": metrics["train_seconds"] / 60 if "train_seconds" in metrics else None,
    }


def costs(task: str, policies: list[str], checkpoint: str | None, with_n2m: bool = True) -> dict:
    """Minutes each method cost to build, from the artifacts (None where not recorded): per
    policy, its training and its N2M checkpoint's collection and training."""
    out: dict = {"policy_training_min": {}, "n2m": {}}
    for policy in policies:
        if with_n2m:
            out["n2m"][policy_label(policy)] = n2m_costs(n2m_checkpoint(task, policy, checkpoint))
        path = policy_path(task, policy)
        train = load_json(repo_path(path).with_name(f"{Path(path).stem}_train_metrics.json"))
        epochs = (train or {}).get("epochs") or []
        seconds = [e["epoch_time_s"] for e in epochs if "epoch_time_s" in e]
        out["policy_training_min"][policy_label(policy)] = sum(seconds) / 60 if seconds else None
    return out


def plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    agg, predictors = result["aggregate"], result["predictors"]
    policies = list(agg)
    width = 0.8 / len(policies)
    fig, ax = plt.subplots(figsize=(1.2 + 1.1 * len(predictors), 3.2))
    x = np.arange(len(predictors))
    for j, p in enumerate(policies):
        means = [agg[p][n]["success_mean"] for n in predictors]
        stds = [agg[p][n]["success_std"] or 0.0 for n in predictors]
        ax.bar(x + (j - (len(policies) - 1) / 2) * width, means, width, yerr=stds,
               capsize=3, label=p)  # fmt: skip
    ax.set_xticks(x, predictors)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success (mean ± std over seeds)")
    if result.get("complete", True):
        title = f"{result['task']}: {result['seeds']} seeds × {result['trials']} trials"
    else:
        done = ", ".join(f"{p} {n}" for p, n in result["seeds_done"].items())
        title = f"{result['task']}: partial, seeds {done} of {result['seeds']}"
    ax.set_title(title)
    ax.legend(fontsize=8)
    fig.tight_layout()
    write_png(path, fig)
    plt.close(fig)


def run(args, command: str) -> dict:
    seeds, trials = (QUICK_SEEDS, QUICK_TRIALS) if args.quick else (args.seeds, args.trials)
    out_dir = args.output_dir
    (out_dir / "runs").mkdir(parents=True, exist_ok=True)
    labels = [policy_label(p) for p in args.policies]
    if len(set(labels)) != len(labels):
        raise UserError(f"--policies: two policies share a name ({labels}); their runs would mix")
    for policy in args.policies:
        path = policy_path(args.task, policy)
        if path != "expert" and not repo_path(path).is_file():
            raise UserError(f"--policies: no checkpoint {path} for policy {policy!r}")
        n2m = n2m_checkpoint(args.task, policy, args.checkpoint)
        if "n2m" in args.predictors and not repo_path(n2m).is_file():
            raise UserError(
                f"no N2M checkpoint {n2m} for policy {policy!r}: N2M learns a policy's "
                "preference from that policy's rollouts (n2m.data.collect --policy, then "
                "n2m.train --copy_to there), or pass --checkpoint for every policy"
            )
    # Seeds outer, policies inner: an interrupted run has every policy at about the same
    # number of seeds, and the results so far are written after each run.
    runs = {policy_label(policy): [] for policy in args.policies}
    build_costs = costs(args.task, args.policies, args.checkpoint, "n2m" in args.predictors)
    result: dict = {}
    for k in range(seeds):
        for policy in args.policies:
            runs[policy_label(policy)].append(
                reposition.run(
                    args.task,
                    args.predictors,
                    trials,
                    reposition.DEFAULT_SEED + k,
                    policy_path(args.task, policy),
                    checkpoint=n2m_checkpoint(args.task, policy, args.checkpoint),
                    workers=args.workers,
                    output=out_dir / "runs" / f"{policy_label(policy)}_seed{k}.json",
                    command=command,
                    backend=args.backend,
                    ray_address=args.ray_address,
                    mobipi_demos=args.mobipi_demos,
                )
            )
            result = {
                "command": command,
                "task": args.task,
                "policies": [policy_label(p) for p in args.policies],
                "predictors": list(args.predictors),
                "seeds": seeds,
                "seeds_done": {label: len(rs) for label, rs in runs.items()},
                "complete": all(len(rs) == seeds for rs in runs.values()),
                "trials": trials,
                "base_seeds": [reposition.DEFAULT_SEED + j for j in range(seeds)],
                "aggregate": aggregate({p: rs for p, rs in runs.items() if rs}, args.predictors),
                "costs": build_costs,
                "wall_time_s": sum(r["wall_time_s"] for rs in runs.values() for r in rs),
            }
            write_json(out_dir / "results.json", result)
            table = "\n".join(benchmark_result_table(result)) + "\n"
            write_atomic(out_dir / "table.md", table.encode())
            plot(result, out_dir / "success.png")
    return result


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m n2m_drake.experiments.benchmark",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--task", required=True, choices=task_names())
    parser.add_argument("--policies", nargs="+", default=["cnn"], help="names or checkpoints")
    parser.add_argument(
        "--predictors", nargs="+", choices=reposition.PREDICTORS,
        default=["oracle", "reachability", "mobipi", "n2m", "heuristic", "stay"],
    )  # fmt: skip
    parser.add_argument("--seeds", type=positive_int, default=6)
    parser.add_argument("--trials", type=positive_int, default=50, help="per seed")
    parser.add_argument("--quick", action="store_true", help=f"{QUICK_SEEDS} × {QUICK_TRIALS}")
    parser.add_argument(
        "--checkpoint",
        help="one N2M checkpoint for every policy (default: each policy's own, "
        "artifacts/checkpoints/<task>.pt for cnn, <task>_<policy>.pt for another)",
    )
    parser.add_argument("--mobipi_demos", help="default outputs/demos/<task>_wide")
    add_workers_argument(parser)
    parser.add_argument("--backend", choices=BACKENDS, default="local")
    parser.add_argument("--ray_address")
    parser.add_argument("--output_dir", type=Path, required=True)
    args = parser.parse_args(argv)
    if args.ray_address and args.backend != "ray":
        parser.error("--ray_address needs --backend ray")
    given = sys.argv[1:] if argv is None else argv
    result = run(args, "python -m n2m_drake.experiments.benchmark " + " ".join(map(str, given)))
    print("\n".join(benchmark_result_table(result)))
    return 0


if __name__ == "__main__":
    raise SystemExit(run_main(main))
