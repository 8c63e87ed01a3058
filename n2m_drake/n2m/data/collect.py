"""Collect N2M raw rollouts: the scene cloud S, then the policy runs from a start pose.

Example::

    python -m n2m_drake.n2m.data.collect --task pick --policy expert --successes 20 \\
        --output_dir outputs/n2m_rollouts/pick --workers 2

Trial i uses seed ``base_seed * 1_000_000 + i``: it fixes the scene randomization, the task
reset, the start pose (uniform in the task's ``--region`` around reference pose i mod K,
design §3: collection = 0.4 × 0.4 m, ±15°), the capture poses and the execution noise.
Before the first step the robot captures the stitched scene cloud S away from the start pose
(the label): at ``--num_capture_poses`` seeded task-area poses, target in view, robot free
(`capture_poses`), it turns in place and takes 4 captures each, its own pixels masked
(``Station.capture_stitched_cloud``), and the clouds are stitched; ``--capture start`` takes
S at the start pose instead (that leaks the label; kept to measure the leak). The head
camera's pose in the base frame, the robot's pixel mask and the target position are stored
beside S; then the policy runs from the start pose. Every finished trial, success or not, is
written atomically with its manifest entry (format: ``n2m_drake/n2m/data/rollouts.py``).
Collection stops once ``--successes`` trials succeeded (with W workers up to W − 1 trials
that were already running finish and are kept as well). SIGTERM or Ctrl-C stops the workers
and keeps every finished trial; a stopped or killed run resumes where it stopped, losing at
most the trials in flight. ``--policy`` is ``expert`` (the task's scripted expert) or the
path of a learned-policy checkpoint, loaded and checked before any worker starts.
``--layouts drop pick_drop`` takes the trials' scenes in turn from those scenarios (a stage's
task in the full job's layout: `Task.scenario`), so a stage's N2M learns the sequence's
scenes too; each rollout records its layout, and evaluation rebuilds that scene.

Scene groups (the paper's generalization study, Q3): ``--scenes K`` collects ``--successes``
/ K successful rollouts in each of K scenes, scene 0 first, then 1, …; a scene is one layout
and one appearance (`n2m_drake.scene`), which ``--vary`` says how the scenes differ in:
``layout`` (scene k: the layout of seed k, the models' own colours) or ``appearance`` (every
scene the layout of ``--layout_seed``, scene k the colours of seed k). Without ``--scenes``,
``--vary appearance`` gives every trial its own colours (seed: the trial's) in the layout of
``--layout_seed``. Scene k's seed is k whatever ``--seed`` is (the trials' own seeds, start
poses and noise, follow ``--seed``; the test scenes of `experiments.reposition`, seeds ≥ 10⁹,
never meet them); each scene gets its share of ``--max_attempts``, and those that spent it
short of their successes are listed in the stats (``scenes_short``). Each rollout records its
scene and its scenario overrides; evaluation rebuilds that scene, and `n2m.train
--max_scenes N` trains on the first N scenes.
"""

from __future__ import annotations

import argparse
import itertools
import shlex
import sys
import time
from dataclasses import dataclass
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
from n2m_drake.n2m.data.capture import capture_poses, capture_scene
from n2m_drake.n2m.data.rollouts import (
    Rollout,
    RolloutWriter,
    SceneCapture,
    manifest_entry,
    rollout_filename,
    save_rollout,
)
from n2m_drake.policies.rollout import StartPose, rollout
from n2m_drake.policies.trials import PolicySpec, check_policy, make_policy, worker_init
from n2m_drake.pool import run_pool
from n2m_drake.scene import SceneGroup, add_vary_arguments
from n2m_drake.tasks import make_task, task_names

CAPTURE_MODES = ("task_area", "start")


@dataclass(frozen=True)
class CollectTrial:
    index: int
    task: str
    seed: int
    region: str
    output_dir: str
    policy: PolicySpec
    capture: str = "task_area"
    num_capture_poses: int = 3
    layout: str | None = None
    scene: int | None = None
    overrides: str | None = None


def trial_layout(index: int, layouts: tuple[str, ...], num_modes: int) -> str | None:
    """Trial `index`'s layout: the layouts take turns per round of the K reference poses, so
    every (reference pose, layout) pair gets the same share of the attempts (of the
    successes, as each layout's yield allows); None for the task's own scene."""
    return layouts[(index // num_modes) % len(layouts)] if layouts else None


def collect_start(index: int, region: str, num_modes: int) -> StartPose:
    """Trial `index` starts in `region` around reference pose ``index mod num_modes``: a task
    with several reference poses (close_drawer's left and right) gets rollouts around each."""
    return StartPose(region=region, reference=index % num_modes)


def run_collect_trial(trial: CollectTrial) -> dict:
    """One trial in this process: rollout with the scene captured at its start; writes the
    rollout file and returns its manifest entry."""
    task = make_task(trial.task)
    policy = make_policy(trial.policy, task)
    outcome = rollout(
        task,
        policy,
        collect_start(trial.index, trial.region, task.num_modes),
        trial.seed,
        layout=trial.layout,
        overrides=trial.overrides,
        start_hook=lambda station, context: capture_scene(
            station,
            context,
            task,
            None
            if trial.capture == "start"
            else capture_poses(
                station,
                context,
                task,
                trial.seed,
                trial.num_capture_poses,
                trial.index % task.num_modes,
            ),
            seed=trial.seed,
        ),
    )
    scene: SceneCapture = outcome.start_data
    record = Rollout(
        index=trial.index,
        seed=trial.seed,
        X_WB=np.asarray(outcome.X_WB_start),
        success=outcome.success,
        cloud=scene.cloud,
        camera=scene.camera,
        p_WTarget=scene.p_WTarget,
        metadata={
            **scene.metadata,
            "task": trial.task,
            "policy": trial.policy.label(),
            "region": trial.region,
            "layout": trial.layout or trial.task,
            "scene": trial.scene,
            "scene_overrides": trial.overrides,
            "reason": outcome.reason,
            "X_WB_reference": outcome.X_WB_reference,
            "sim_time_s": outcome.sim_time_s,
            "wall_time_s": outcome.wall_time_s,
            "policy_steps": outcome.policy_steps,
        },
    )
    name = rollout_filename(trial.index)
    save_rollout(Path(trial.output_dir) / name, record)
    info = {"wall_time_s": outcome.wall_time_s, "sim_time_s": outcome.sim_time_s}
    if trial.scene is not None:
        info["scene"] = trial.scene
    return manifest_entry(record, name, info)


def collect(
    task: str,
    policy: PolicySpec,
    output_dir: str | Path,
    successes: int,
    *,
    workers: int = 1,
    base_seed: int = 0,
    region: str = "collection",
    max_attempts: int | None = None,
    progress: bool = True,
    capture: str = "task_area",
    num_capture_poses: int = 3,
    layouts: tuple[str, ...] = (),
    scenes: SceneGroup | None = None,
    command: str = "",
) -> dict:
    """Runs trials until the directory holds `successes` successful rollouts (or
    `max_attempts` trials in all); returns the manifest's stats. `capture`: where S is
    captured from — ``task_area`` (`num_capture_poses` seeded poses, `capture_poses`) or
    ``start`` (the start pose itself: leaks the label, kept for the leak measurement).
    `layouts`: scenarios whose scenes the trials take in turn (`trial_layout`; a task name is
    its own scene) instead of the task's own alone. `scenes`: a scene group (the module
    docstring); with a scene count, `successes` are split evenly over the scenes. `command`
    (the CLI line) is kept in the manifest's ``commands``, so the directory says how to make
    it again."""
    if capture not in CAPTURE_MODES:
        raise UserError(f"capture must be one of {CAPTURE_MODES}, not {capture!r}")
    params = {"base_seed": base_seed, "region": region, "capture": capture}
    if capture == "task_area":
        params["num_capture_poses"] = int(num_capture_poses)
    layouts = tuple(layouts)
    if layouts:
        for layout in layouts:  # a bad layout fails here, not in every worker
            make_task(task).scenario(0, layout=layout)
        params["layouts"] = list(layouts)
    scenes = scenes or SceneGroup()
    if scenes != SceneGroup():
        if layouts:
            raise UserError("--layouts and a scene group (--vary/--scenes) cannot be combined")
        params["scenes"] = scenes.params()
        make_task(task).scenario(0, scenes.overrides(0, 0))  # a bad group fails here
    num_modes = make_task(task).num_modes
    check_policy(policy)
    writer = RolloutWriter(output_dir, task, policy.label(), collect=params)
    if writer.manifest["collect"] != params:
        raise UserError(
            f"{output_dir} was collected with {writer.manifest['collect']}, not {params}; "
            "use the same parameters to resume, or another --output_dir"
        )
    if command and command not in writer.manifest.setdefault("commands", []):
        writer.manifest["commands"].append(command)
        writer.write()
    if scenes.count is not None and successes != scenes.count * scenes.per_scene:
        raise UserError(
            f"{successes} successes are not {scenes.per_scene} in each of {scenes.count} scenes"
        )
    max_attempts = max_attempts if max_attempts is not None else 20 * successes
    # A scene gets its share of the attempts: one where the policy rarely succeeds cannot
    # use up the others'.
    per_scene_attempts = None if scenes.count is None else -(-max_attempts // scenes.count)
    done = writer.done_indices
    todo = (i for i in itertools.count() if i not in done)

    def per_scene(successes_only: bool) -> dict[int, int]:
        counts: dict[int, int] = {}
        for e in writer.manifest["rollouts"]:
            if (e["success"] or not successes_only) and e.get("scene") is not None:
                counts[e["scene"]] = counts.get(e["scene"], 0) + 1
        return counts

    def next_scene() -> int | None:
        return scenes.scene_of(per_scene(True), per_scene(False), per_scene_attempts)

    def make(i: int) -> CollectTrial:
        seed = base_seed * 1_000_000 + i
        scene = next_scene()
        return CollectTrial(
            i,
            task,
            seed,
            region,
            str(output_dir),
            policy,
            capture,
            num_capture_poses,
            trial_layout(i, layouts, num_modes),
            scene,
            scenes.overrides(scene, seed),
        )

    def need_more(in_flight: int) -> bool:
        attempts = len(writer.manifest["rollouts"]) + in_flight
        if scenes.count is not None:
            short = next_scene() < scenes.count
        else:
            short = writer.num_successes < successes
        return short and attempts < max_attempts

    t0 = time.perf_counter()
    bar = tqdm(
        total=successes,
        initial=min(writer.num_successes, successes),
        desc=f"n2m rollouts {task}",
        unit="success",
        disable=not progress,
    )

    def on_entry(trial: CollectTrial, entry: dict) -> None:
        writer.record(entry)
        bar.update(int(entry["success"]) if writer.num_successes <= successes else 0)
        bar.set_postfix(attempts=len(writer.manifest["rollouts"]))

    try:
        run_pool(
            run_collect_trial,
            lambda in_flight: make(next(todo)) if need_more(in_flight) else None,
            on_entry,
            workers=workers,
            initializer=worker_init,
        )
    except StopSignalError as e:
        writer.write()  # a manifest (and its parameters) even if nothing had finished
        raise StopSignalError(
            e.signum,
            f"{e}: {len(writer.manifest['rollouts'])} finished rollouts are kept in "
            f"{output_dir}; the same command resumes",
        ) from None
    finally:
        bar.close()
    entries = writer.manifest["rollouts"]
    stats = writer.manifest.get("stats", {})
    stats = {
        "attempts": len(entries),
        "successes": writer.num_successes,
        "wall_time_s": float(stats.get("wall_time_s", 0.0)) + time.perf_counter() - t0,
        "mean_trial_wall_time_s": float(np.mean([e.get("wall_time_s", 0.0) for e in entries]))
        if entries
        else 0.0,
    }
    if scenes.count is not None:  # scenes that spent their attempts short of their share
        got = per_scene(True)
        stats["scenes_short"] = [k for k in range(scenes.count) if got.get(k, 0) < scenes.per_scene]
    writer.manifest["stats"] = stats
    writer.write()
    return stats


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m n2m_drake.n2m.data.collect",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--task", required=True, choices=task_names())
    parser.add_argument("--policy", default="expert", help="expert, or a checkpoint path")
    parser.add_argument("--successes", type=positive_int, required=True, help="successful rollouts")
    parser.add_argument("--output_dir", type=Path, required=True)
    add_workers_argument(parser)
    parser.add_argument("--seed", type=int, default=0, help="base seed")
    parser.add_argument(
        "--region", default="collection", choices=("collection", "reachability", "task_area")
    )
    parser.add_argument(
        "--max_attempts", type=positive_int, default=None, help="default 20 × successes"
    )
    parser.add_argument(
        "--capture", default="task_area", choices=CAPTURE_MODES,
        help="where S is captured from: seeded task-area poses (default) or the start pose "
        "(leaks the label; for measuring the leak)",
    )  # fmt: skip
    parser.add_argument(
        "--num_capture_poses", type=positive_int, default=3,
        help="task-area poses S is stitched from (each a turn in place)",
    )  # fmt: skip
    parser.add_argument(
        "--layouts", nargs="+", default=(),
        help="scenarios whose scenes the trials take in turn, e.g. 'drop pick_drop': the "
        "task's own and the full job's (default: the task's own only)",
    )  # fmt: skip
    add_vary_arguments(parser, "the scenes")
    parser.add_argument(
        "--scenes", type=positive_int,
        help="collect --successes / SCENES successes in each of SCENES scenes (default: "
        "every trial its own scene)",
    )  # fmt: skip
    args = parser.parse_args(argv)
    check_output_dir(args.output_dir)
    if args.scenes is not None and args.successes % args.scenes:
        raise UserError(f"--successes {args.successes} is not a multiple of --scenes {args.scenes}")
    scenes = SceneGroup(
        args.vary,
        args.layout_seed,
        args.scenes,
        None if args.scenes is None else args.successes // args.scenes,
    )
    if args.policy == "expert":
        policy = PolicySpec("expert")
    else:
        if not Path(args.policy).is_file():
            raise UserError(f"--policy: {args.policy} is neither 'expert' nor a checkpoint file")
        policy = PolicySpec("learned", checkpoint=str(args.policy))
    stats = collect(
        args.task,
        policy,
        args.output_dir,
        args.successes,
        workers=args.workers,
        base_seed=args.seed,
        region=args.region,
        max_attempts=args.max_attempts,
        capture=args.capture,
        num_capture_poses=args.num_capture_poses,
        layouts=tuple(args.layouts),
        scenes=scenes,
        command="python -m n2m_drake.n2m.data.collect "
        + shlex.join(map(str, sys.argv[1:] if argv is None else argv)),
    )
    print(
        f"{args.task}/{policy.label()}: {stats['successes']} successes in {stats['attempts']} "
        f"attempts, {stats['wall_time_s']:.0f} s wall in all → {args.output_dir}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(run_main(main))
