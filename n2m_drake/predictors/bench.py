"""Predictor timings on the same observations, and what the reachability judgement is worth.

``bench_predictors(num=20)`` is the ``predictors`` section of ``python -m n2m_drake.bench``:
mean ± std wall time (keys ``<name>_s_mean`` / ``<name>_s_std``) of each predictor over
``num`` predictions that cycle through pick observations — stitched scene clouds captured
at task-area poses of a few seeded scenes (N2M, when its pick checkpoint is shipped, gets the
head camera's single view at the same poses: its runtime input). Mobi-π, seconds per
prediction, runs ``mobipi_num`` times.

``reachability_validation(seeds)`` measures, per pick scene, the fraction of task-area
poses the reachability predictor judges feasible, and how often the scripted expert
succeeds from the poses it chooses (``random`` and ``best``) and from task-area poses it
rejects. ``python -m n2m_drake.predictors.bench --help``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from n2m_drake.cli import run_main
from n2m_drake.paths import ARTIFACTS_DIR, OUTPUTS_DIR
from n2m_drake.predictors.reach_targets import reach_targets

DEMOS = OUTPUTS_DIR / "demos" / "pick"
N2M_CHECKPOINT = ARTIFACTS_DIR / "checkpoints" / "pick.pt"
SCENE_SEEDS = (0, 1)
POSES_PER_SCENE = 2


def pick_scene(seed: int):
    """(task, station, root context, reference pose, target position) of a pick trial."""
    from n2m_drake.policies.rollout import build_rollout
    from n2m_drake.tasks import make_task

    task = make_task("pick")
    station, _, diagram = build_rollout(task, task.make_expert(None), seed)
    context = diagram.CreateDefaultContext()
    reference = task.reference_poses(station, context)[0]
    return task, station, context, reference, task.target_position(station, context)


def task_area_poses(reference, p_target, seed: int, num: int) -> np.ndarray:
    """Navigation end poses as the rollouts' ``StartPose(region="task_area")`` draws them."""
    from n2m_drake.tasks.regions import TASK_AREA, sample_region, target_in_view

    rng = np.random.default_rng([seed, 4, 1])
    return sample_region(
        TASK_AREA, reference, rng, num, p_WTarget=p_target, accept=target_in_view(p_target)
    )


def observe(station, context, nav_pose, p_target, reference):
    """The observation at a navigation pose: the stitched cloud captured there."""
    from n2m_drake.predictors.base import Observation

    station.set_base_pose(context, nav_pose)
    cloud = station.capture_stitched_cloud(context)
    return Observation(
        cloud, np.asarray(nav_pose), p_WTarget=p_target, X_WRef_cheat=reference[None]
    )


def reference_features(features, seeds=range(100, 110)):
    """The policy's training observations: first demo frames if ``DEMOS`` exists, else views
    rendered at the reference pose of other seeded scenes (what the demos start from)."""
    from n2m_drake.predictors.mobipi import load_reference_images, make_station_renderer

    if (DEMOS / "manifest.json").is_file():
        return features(load_reference_images(DEMOS)), str(DEMOS)
    images = []
    for seed in seeds:
        _, station, context, reference, _ = pick_scene(seed)
        images.append(make_station_renderer(station, context)(reference))
    return features(np.stack(images)), "rendered_reference_views"


def _stats(name: str, times: list[float]) -> dict:
    return {f"{name}_s_mean": float(np.mean(times)), f"{name}_s_std": float(np.std(times))}


def bench_predictors(num: int = 20, mobipi_num: int = 3) -> dict:
    """Wall time per prediction of every baseline on the same pick observations."""
    from n2m_drake.predictors import make_predictor
    from n2m_drake.predictors.base import Observation
    from n2m_drake.predictors.config import N2M, Heuristic, MobiPi, Oracle, Reachability, Stay
    from n2m_drake.predictors.mobipi import PatchStatistics, make_station_renderer

    scenes, head_views = [], []
    for seed in SCENE_SEEDS:
        _, station, context, reference, p_target = pick_scene(seed)
        for nav in task_area_poses(reference, p_target, seed, POSES_PER_SCENE):
            obs = observe(station, context, nav, p_target, reference)
            scenes.append((obs, make_station_renderer(station, context)))
            # N2M reads the head camera's single view (the station's predictor input).
            head_views.append(Observation(station.capture_cloud(context), np.asarray(nav)))
    out = {"num_observations": len(scenes), "num_predictions": num}
    simple = {
        "stay": make_predictor(Stay()),
        "heuristic": make_predictor(Heuristic()),
        "oracle": make_predictor(Oracle()),
        "reachability": make_predictor(Reachability(), task="pick"),
        "reachability_best": make_predictor(Reachability(mode="best"), task="pick"),
    }
    observations = {name: [obs for obs, _ in scenes] for name in simple}
    if N2M_CHECKPOINT.is_file():
        simple["n2m"] = make_predictor(N2M(checkpoint=str(N2M_CHECKPOINT)), task="pick")
        observations["n2m"] = head_views
    for name, predictor in simple.items():
        views = observations[name]
        predictor.predict(views[0])  # warm-up (caches, lazy imports)
        times, feasible = [], []
        for i in range(num):
            t = time.perf_counter()
            prediction = predictor.predict(views[i % len(views)])
            times.append(time.perf_counter() - t)
            feasible.append(prediction.diagnostics.get("fraction_feasible", np.nan))
        out.update(_stats(name, times))
        if name.startswith("reachability"):
            out[f"{name}_fraction_feasible_mean"] = float(np.mean(feasible))
    refs, source = reference_features(PatchStatistics())
    config = MobiPi()
    times, evaluations, scores, distances = [], [], [], []
    for i in range(mobipi_num):
        obs, renderer = scenes[i % len(scenes)]
        predictor = make_predictor(config, task="pick", renderer=renderer, reference_features=refs)
        t = time.perf_counter()
        prediction = predictor.predict(obs)
        times.append(time.perf_counter() - t)
        evaluations.append(prediction.diagnostics["num_evaluations"])
        if prediction.X_WB is not None:
            scores.append(prediction.diagnostics["best_score"])
            # How far from the demos' pose it ends up (ground truth, for the report only).
            distances.append(np.linalg.norm(prediction.X_WB[:2] - obs.X_WRef_cheat[0, :2]))
    out.update(_stats("mobipi", times))
    out.update(
        mobipi_num=mobipi_num,
        mobipi_evaluations=float(np.mean(evaluations)),
        mobipi_best_score_mean=float(np.mean(scores)) if scores else float("nan"),
        mobipi_reference_distance_m_mean=float(np.mean(distances)) if distances else float("nan"),
        mobipi_references_from_demos=float(source != "rendered_reference_views"),
    )
    return out


def reachability_validation(seeds=range(10), num_area_poses: int = 300) -> dict:
    """Per pick scene (seed): capture the cloud at a task-area pose, judge ``num_area_poses``
    task-area poses, predict (``random`` and ``best``), and roll the scripted expert out from
    each prediction and from one task-area pose judged infeasible, with the trial's seed."""
    from n2m_drake.policies.rollout import StartPose, rollout
    from n2m_drake.predictors.config import Reachability
    from n2m_drake.predictors.panda_kinematics import PandaArm
    from n2m_drake.predictors.reachability import ReachabilityPredictor

    arm = PandaArm()
    predictors = {
        mode: ReachabilityPredictor(Reachability(mode=mode), task="pick", arm=arm)
        for mode in ("random", "best")
    }
    trials = []
    for seed in seeds:
        task, station, context, reference, p_target = pick_scene(seed)
        nav = task_area_poses(reference, p_target, seed, 1)[0]
        obs = observe(station, context, nav, p_target, reference)
        area = task_area_poses(reference, p_target, seed + 1000, num_area_poses)
        judge = predictors["random"]
        targets = reach_targets("pick", p_target, obs.cloud, obs.X_WB, arm.home_tcp_B)
        judged = judge.evaluate(area, judge.scene_points(obs), targets)
        feasible = judged["feasible"]
        trial = {"seed": int(seed), "task_area_fraction_feasible": float(feasible.mean())}
        trial.update({f"task_area_fraction_{k}": float(judged[k].mean())
                      for k in ("footprint_free", "in_reach", "ik_reached")})  # fmt: skip
        starts = {}
        for mode, predictor in predictors.items():
            prediction = predictor.predict(obs)
            if prediction.X_WB is not None:
                starts[mode] = prediction.X_WB
        if (~feasible).any():
            starts["rejected"] = area[np.flatnonzero(~feasible)[0]]
        # Rejected by the arm (out of reach, IK or collision), not by the footprint: the
        # judgement that is not obvious.
        by_arm = judged["footprint_free"] & ~feasible
        if by_arm.any():
            starts["rejected_by_arm"] = area[np.flatnonzero(by_arm)[0]]
        for name, pose in starts.items():
            outcome = rollout(task, task.make_expert(None), StartPose(world=tuple(pose)), seed)
            trial[name] = {"X_WB": [float(v) for v in pose], "success": outcome.success,
                           "reason": outcome.reason}  # fmt: skip
        trials.append(trial)
        print(json.dumps(trial), flush=True)

    def rate(name):
        runs = [t[name]["success"] for t in trials if name in t]
        return {"successes": int(sum(runs)), "trials": len(runs)}

    return {
        "task_area_fraction_feasible_mean": float(
            np.mean([t["task_area_fraction_feasible"] for t in trials])
        ),
        "expert_from_random": rate("random"),
        "expert_from_best": rate("best"),
        "expert_from_rejected": rate("rejected"),
        "expert_from_rejected_by_arm": rate("rejected_by_arm"),
        "trials": trials,
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m n2m_drake.predictors.bench", description=__doc__
    )
    parser.add_argument("--num", type=int, default=20, help="predictions per fast predictor")
    parser.add_argument("--mobipi_num", type=int, default=3, help="Mobi-π predictions")
    parser.add_argument(
        "--validation_seeds",
        type=int,
        default=0,
        help="also run the reachability validation on this many pick scenes",
    )
    parser.add_argument("--output", type=Path, required=True, help="JSON file to write")
    args = parser.parse_args(argv)
    results = {"predictors": bench_predictors(args.num, args.mobipi_num)}
    print(json.dumps(results, indent=2), flush=True)
    if args.validation_seeds:
        results["reachability_validation"] = reachability_validation(range(args.validation_seeds))
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(json.dumps(results, indent=2))
    print(f"wrote {args.output}")
    return 0


if __name__ == "__main__":
    raise SystemExit(run_main(main))
