"""Record scripted-expert demonstrations from the task's reference pose(s).

Example::

    python -m n2m_drake.policies.collect_demos --task pick --num 150 \\
        --output_dir outputs/demos/pick --workers 2

Episode i uses seed ``base_seed * 1_000_000 + i`` (scene randomization and
execution noise) and starts at reference pose ``i mod K`` offset uniformly by
±``--depth_noise_m`` along its heading, ±``--lateral_noise_m`` across it and
±``--yaw_noise_deg``; all three default to the task's own spread (`Task.demo_spread`, e.g.
pick ±8 cm / ±12 cm / ±10°: design §4, RoboCasa-like jitter, justified in each task
module). The executed actions carry ``--action_noise_m`` of Gaussian noise per step while
the recorded labels stay clean. ``--random_appearance`` gives every episode furniture colours
drawn from its seed. Every episode (success or not) is
written atomically with its manifest entry, so a killed run resumes where it
stopped (``--num`` counts episodes, not successes). See
``n2m_drake/policies/demos.py`` for the format.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from n2m_drake.cli import (
    StopSignalError,
    UserError,
    add_workers_argument,
    check_output_dir,
    positive_int,
    run_main,
)
from n2m_drake.policies.demos import DemoWriter
from n2m_drake.policies.rollout import StartPose
from n2m_drake.policies.trials import PolicySpec, TrialSpec, run_trials
from n2m_drake.scene import trial_appearance
from n2m_drake.tasks import make_task, task_names

START_STREAM = 11


def start_spread(
    task_name: str,
    depth_noise_m: float | None = None,
    lateral_noise_m: float | None = None,
    yaw_noise_deg: float | None = None,
) -> dict[str, float]:
    """The demo start spread: the given values, the task's `demo_spread` where None."""
    given = (depth_noise_m, lateral_noise_m, yaw_noise_deg)
    names = ("depth_noise_m", "lateral_noise_m", "yaw_noise_deg")
    spread = make_task(task_name).demo_spread
    return {n: float(d if v is None else v) for n, v, d in zip(names, given, spread, strict=True)}


def demo_trials(
    task_name: str,
    indices,
    *,
    base_seed: int,
    depth_noise_m: float,
    lateral_noise_m: float,
    yaw_noise_deg: float,
    action_noise_m: float,
    random_appearance: bool = False,
) -> list[TrialSpec]:
    """The (deterministic) trial specs of demo episodes ``indices`` (with `random_appearance`,
    each in furniture colours of its own seed: `scene.trial_appearance`)."""
    task = make_task(task_name)
    trials = []
    for i in indices:
        seed = base_seed * 1_000_000 + i
        rng = np.random.default_rng([seed, START_STREAM])
        dx, dy = rng.uniform(-1.0, 1.0, 2) * (depth_noise_m, lateral_noise_m)
        dyaw = np.radians(rng.uniform(-yaw_noise_deg, yaw_noise_deg))
        start = StartPose(offset=(float(dx), float(dy), float(dyaw)), reference=i % task.num_modes)
        trials.append(
            TrialSpec(
                index=i,
                task=task_name,
                start=start,
                seed=seed,
                record=True,
                action_noise_m=action_noise_m,
                overrides=trial_appearance(seed) if random_appearance else None,
            )
        )
    return trials


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m n2m_drake.policies.collect_demos",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--task", required=True, choices=task_names())
    parser.add_argument(
        "--num", type=positive_int, required=True, help="episodes to record in total"
    )
    parser.add_argument("--output_dir", type=Path, required=True)
    add_workers_argument(parser)
    parser.add_argument("--seed", type=int, default=0, help="base seed")
    for name, unit in (("depth", "m"), ("lateral", "m"), ("yaw", "deg")):
        parser.add_argument(
            f"--{name}_noise_{unit}", type=float, help="start spread ± (default: the task's)"
        )
    parser.add_argument("--action_noise_m", type=float, default=0.005)
    parser.add_argument(
        "--random_appearance", action="store_true",
        help="every episode in furniture colours of its own seed (a policy trained on them "
        "finds the objects in recoloured scenes: the appearance generalization group)",
    )  # fmt: skip
    args = parser.parse_args(argv)
    check_output_dir(args.output_dir)
    spread = start_spread(args.task, args.depth_noise_m, args.lateral_noise_m, args.yaw_noise_deg)

    params = {
        "base_seed": args.seed,
        **spread,
        "action_noise_m": args.action_noise_m,
        # Only when set, so directories recorded before the flag existed still resume.
        **({"random_appearance": True} if args.random_appearance else {}),
    }
    writer = DemoWriter(args.output_dir, args.task, metadata={"collect": params})
    if writer.manifest["metadata"].get("collect", params) != params:
        raise UserError(
            f"--output_dir: {args.output_dir} was collected with "
            f"{writer.manifest['metadata']['collect']}; "
            "use the same parameters to resume, or another directory"
        )
    todo = [i for i in range(args.num) if i not in writer.done_indices]
    trials = demo_trials(args.task, todo, **params)
    t0 = time.perf_counter()
    bar = tqdm(total=args.num, initial=args.num - len(todo), desc=f"demos {args.task}", unit="ep")

    def record(trial, outcome) -> None:
        writer.add(
            trial.index,
            outcome.episode,
            info={"reason": outcome.reason, "sim_time_s": outcome.sim_time_s},
        )
        bar.update(1)

    try:
        run_trials(trials, PolicySpec("expert"), record, workers=args.workers)
    except StopSignalError as e:
        raise StopSignalError(
            e.signum,
            f"{e}: {len(writer.manifest['episodes'])} finished episodes are kept in "
            f"{args.output_dir}; the same command resumes",
        ) from None
    finally:
        bar.close()
    episodes = writer.manifest["episodes"]
    successes = sum(e["success"] for e in episodes)
    print(
        f"{args.task}: {successes}/{len(episodes)} successful episodes in {args.output_dir} "
        f"({time.perf_counter() - t0:.0f} s this run)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(run_main(main))
