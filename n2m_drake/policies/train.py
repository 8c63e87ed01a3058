"""Behaviour-cloning CLI: trains a registered policy on a demo directory.

    python -m n2m_drake.policies.train --task pick --policy cnn --demos demos/pick \\
        --output_dir outputs [--epochs N] [--max_minutes M] [--seed S] [--debug]
    python -m n2m_drake.policies.train --resume outputs/<date>/<time>_pick_cnn_s0

A run directory ``<output_dir>/<date>/<time>_<task>_<policy>_s<seed>/`` holds
``config.json`` (everything resolved: policy and train config, demo split),
``metrics.json`` (per epoch), ``checkpoint_last.pt`` and ``checkpoint_best.pt``
(`registry.load_policy` reads either). ``--debug`` trains 2 short epochs on 6 episodes.
``--resume`` continues from ``checkpoint_last.pt`` with the stored config (bit-identical
to an uninterrupted run); ``--epochs`` there lengthens the run and its cosine schedule.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import torch

from n2m_drake.cli import (
    DefaultsHelpFormatter,
    UserError,
    check_output_dir,
    nonneg_float,
    parse_json_object,
    positive_float,
    positive_int,
    run_main,
)
from n2m_drake.policies.bc import CHECKPOINT_BEST, CHECKPOINT_LAST, CONFIG, TrainConfig, train_bc
from n2m_drake.policies.demos import read_manifest
from n2m_drake.policies.learned import ExecutionConfig
from n2m_drake.policies.registry import POLICIES, make_config, policy_spec
from n2m_drake.runs import make_run_dir

# Sized for ~150 demos x 60 steps at 96 px (~8k training samples per epoch) on 2 idle CPU
# cores: measured ~16 s (cnn) and ~35 s (transformer) per epoch, so ~16 and ~18 min;
# --max_minutes (default 30) is the hard cap when the machine is shared.
DEFAULT_EPOCHS = {"cnn": 60, "transformer": 30}
DEBUG = {"epochs": 2, "max_episodes": 6, "max_batches_per_epoch": 3, "batch_size": 16}


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="python -m n2m_drake.policies.train",
        description=__doc__.split("\n\n")[0],
        formatter_class=DefaultsHelpFormatter,
    )
    parser.add_argument("--task", help="task name; must match the demo manifest")
    parser.add_argument("--policy", default="cnn", choices=sorted(POLICIES))
    parser.add_argument("--demos", help="demo directory (manifest.json + episode_*.npz)")
    parser.add_argument("--output_dir", default="outputs", help="root of run directories")
    parser.add_argument(
        "--epochs", type=positive_int, help=f"epochs (default per policy: {DEFAULT_EPOCHS})"
    )
    parser.add_argument(
        "--max_minutes", type=float, default=30.0,
        help="stop cleanly after this much training time (<= 0: no limit)",
    )  # fmt: skip
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--batch_size", type=positive_int)
    parser.add_argument("--lr", type=positive_float, help="default per policy (registry)")
    parser.add_argument("--image_size", type=positive_int, help="policy input size in px")
    parser.add_argument(
        "--policy_text", default="{}",
        help='JSON overrides of the policy config, e.g. \'{"head": "flatten"}\'',
    )  # fmt: skip
    parser.add_argument(
        "--execution", choices=("ensemble", "receding"), default="ensemble",
        help="how chunks become actions at rollout (chunked policies)",
    )  # fmt: skip
    parser.add_argument(
        "--color_jitter", type=nonneg_float, help="colour jitter amplitude (0: off)"
    )
    parser.add_argument("--num_threads", type=positive_int, help="torch CPU threads")
    parser.add_argument("--strict", action="store_true", help="a corrupt episode is an error")
    parser.add_argument("--debug", action="store_true", help="tiny run, finishes in seconds")
    parser.add_argument("--no_progress", action="store_true", help="no progress bar")
    parser.add_argument("--resume", type=Path, help="run directory to continue")
    args = parser.parse_args(argv)
    if args.resume is None and (args.task is None or args.demos is None):
        parser.error("--task and --demos are required (unless --resume)")
    return args


def main(argv: list[str] | None = None) -> Path:
    args = parse_args(argv)
    if args.num_threads:
        torch.set_num_threads(args.num_threads)
    max_minutes = args.max_minutes if args.max_minutes and args.max_minutes > 0 else None
    progress = not args.no_progress
    if args.resume is not None:
        run_dir = args.resume
        if not (run_dir / CONFIG).is_file():
            raise UserError(f"--resume: {run_dir} has no {CONFIG} (is it a policies.train run?)")
        stored = json.loads((run_dir / CONFIG).read_text())
        task, name, demos = stored["task"], stored["policy"], stored["demos"]
        policy_config = make_config(name, stored["policy_config"])
        execution = ExecutionConfig(**stored["execution"])
        train = dataclasses.replace(
            TrainConfig(**stored["train"]), max_minutes=max_minutes, progress=progress,
            **({"epochs": args.epochs} if args.epochs is not None else {}),
        )  # fmt: skip
    else:
        task, name, demos = args.task, args.policy, args.demos
        check_output_dir(args.output_dir)
        overrides = parse_json_object(
            args.policy_text, "--policy_text", 'write an object such as \'{"head": "flatten"}\''
        )
        read_manifest(demos)  # a missing or corrupt demo directory, before any work
        if args.image_size is not None:
            overrides["image_size"] = args.image_size
        try:
            policy_config = make_config(name, overrides)
        except (TypeError, ValueError) as e:
            raise UserError(f"--policy_text: {e}") from None
        execution = ExecutionConfig(mode=args.execution)
        fields = {
            "epochs": args.epochs or DEFAULT_EPOCHS.get(name, 50),
            "lr": args.lr or policy_spec(name).default_lr,
            "seed": args.seed,
            "max_minutes": max_minutes,
            "progress": progress,
        }
        if args.batch_size:
            fields["batch_size"] = args.batch_size
        if args.color_jitter is not None:
            fields["color_jitter"] = args.color_jitter
        if args.debug:
            fields.update(DEBUG)
        train = TrainConfig(**fields)
        run_dir = make_run_dir(
            args.output_dir, task, name + ("_debug" if args.debug else ""), args.seed
        )
    print(f"run directory: {run_dir}", file=sys.stderr)
    result = train_bc(
        task=task,
        policy_name=name,
        policy_config=policy_config,
        demos_dir=demos,
        run_dir=run_dir,
        config=train,
        execution=execution,
        resume=args.resume is not None,
        strict=args.strict,
    )
    sizes = {
        f: f"{(run_dir / f).stat().st_size / 2**20:.2f} MB"
        for f in (CHECKPOINT_BEST, CHECKPOINT_LAST)
        if (run_dir / f).is_file()
    }
    print(
        f"done ({result.stopped}): {len(result.metrics)} epochs, best val loss "
        f"{result.best_val_loss:.4f}, {sizes}, {run_dir}",
        file=sys.stderr,
    )
    return run_dir


if __name__ == "__main__":
    raise SystemExit(run_main(main))
