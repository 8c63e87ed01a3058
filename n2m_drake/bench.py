"""One benchmark entry point: ``python -m n2m_drake.bench [--only SECTION] --output FILE.json``.

Each section measures one stage and returns a flat dict of numbers; the JSON
holds one object per section, each with the CPU it ran on (``cpu``: model, torch's
capability, the precision chosen), plus the machine of the last run. With ``--only``
the other sections already in FILE.json are kept. Speed targets live here, not in
timed tests.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from n2m_drake.cli import check_output_file, parse_json_object, run_main
from n2m_drake.cpu import cpu_info
from n2m_drake.paths import DIAGRAMS_DIR
from n2m_drake.runs import write_json


def bench_sim(duration_s: float = 3.0) -> dict:
    """Real-time rate of the pick scene with the arm waving and the camera at 10 Hz."""
    from n2m_drake.scenario import load_scenario
    from n2m_drake.simulate import simulate

    scenario = load_scenario(filename=DIAGRAMS_DIR / "pick.yaml")
    result = simulate(scenario, duration_s=duration_s, arm_motion="wave")
    m = result.metrics
    rollouts = bench_rollouts()
    return {
        **rollouts,
        "realtime_rate": m["realtime_rate"],
        "sim_time_s": m["sim_time_s"],
        "wall_time_s": m["wall_time_s"],
        "build_time_s": m["build_time_s"],
        "time_step_s": scenario.plant_config.time_step,
        "camera_fps": scenario.head_camera.fps,
    }


def bench_rollouts(seeds: tuple[int, ...] = (0, 1, 2)) -> dict:
    """Real-time rate of policy rollouts as collection runs them: the pick expert from the
    reference pose (policy camera at 10 Hz, no head-camera streaming), one process; the
    rate is sim time over the simulation's wall time, `rollout_setup_s` is the rest of a
    trial (station build, reset)."""
    from n2m_drake.policies.rollout import StartPose, rollout
    from n2m_drake.tasks import make_task

    task = make_task("pick")
    sim_s = wall_s = setup_s = 0.0
    successes = 0
    for seed in seeds:
        outcome = rollout(task, task.make_expert(None), StartPose(), seed)
        sim_s += outcome.sim_time_s
        wall_s += outcome.sim_wall_time_s
        setup_s += outcome.wall_time_s - outcome.sim_wall_time_s
        successes += int(outcome.success)
    return {
        "rollout_realtime_rate": sim_s / wall_s,
        "rollout_setup_s": setup_s / len(seeds),
        "rollout_successes": successes,
        "rollout_trials": len(seeds),
    }


def bench_render(num_frames: int = 40) -> dict:
    """Head-camera render time per 320×240 frame (colour, depth, label) and cloud costs."""
    from n2m_drake.scenario import load_scenario
    from n2m_drake.station import build_station

    station = build_station(load_scenario(filename=DIAGRAMS_DIR / "pick.yaml"))
    context = station.diagram.CreateDefaultContext()
    sensor_context = station.camera.GetMyContextFromRoot(context)
    start = station.base_pose(context)
    color_ms, depth_ms, label_ms, cloud_ms = [], [], [], []
    for i in range(num_frames):
        # A new base yaw per frame invalidates the cached images.
        station.set_base_pose(context, start + [0.0, 0.0, 0.01 * (i + 1)])
        timings = []
        for port in (
            station.camera.color_image_output_port(),
            station.camera.depth_image_32F_output_port(),
            station.camera.label_image_output_port(),
        ):
            t = time.perf_counter()
            port.Eval(sensor_context)
            timings.append(1e3 * (time.perf_counter() - t))
        t = time.perf_counter()
        station.capture_cloud(context)
        cloud_ms.append(1e3 * (time.perf_counter() - t))
        color_ms.append(timings[0])
        depth_ms.append(timings[1])
        label_ms.append(timings[2])
    frame_ms = np.add(np.add(color_ms, depth_ms), label_ms)
    t = time.perf_counter()
    cloud = station.capture_stitched_cloud(context)
    stitched_ms = 1e3 * (time.perf_counter() - t)
    return {
        "frame_ms": float(np.median(frame_ms)),
        "color_ms": float(np.median(color_ms)),
        "depth_ms": float(np.median(depth_ms)),
        "label_ms": float(np.median(label_ms)),
        "cloud_from_cached_images_ms": float(np.median(cloud_ms)),
        "stitched_capture_ms": stitched_ms,
        "stitched_points": len(cloud),
        "num_frames": num_frames,
        "width": station.intrinsics.width,
        "height": station.intrinsics.height,
    }


def bench_perception() -> dict:
    from n2m_drake.perception.bench import bench_perception as run

    return run()


def bench_n2m_model() -> dict:
    from n2m_drake.n2m.bench import bench_n2m_forward

    return bench_n2m_forward()


def bench_n2m() -> dict:
    from n2m_drake.n2m.bench import bench_n2m_inference

    return bench_n2m_inference()


def bench_augment() -> dict:
    from n2m_drake.n2m.bench import bench_augment as run

    return run()


def bench_predictors() -> dict:
    from n2m_drake.predictors.bench import bench_predictors as run

    return run()


def bench_planner() -> dict:
    """OMPL base plans across the pick_drop room, table and bin as obstacles (≤ 20 ms)."""
    from n2m_drake.planning.bench import bench_planner as run

    return run()


SECTIONS: dict[str, Callable[[], dict]] = {
    "sim": bench_sim,
    "render": bench_render,
    "perception": bench_perception,
    "augment": bench_augment,
    "n2m_model": bench_n2m_model,
    "n2m": bench_n2m,
    "predictors": bench_predictors,
    "planner": bench_planner,
}


def machine_info() -> dict:
    return {
        **cpu_info(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "ld_preload": os.environ.get("LD_PRELOAD", ""),
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m n2m_drake.bench", description=__doc__)
    parser.add_argument(
        "--only",
        action="append",
        choices=sorted(SECTIONS),
        help="run only this section (repeatable)",
    )
    parser.add_argument("--output", type=Path, required=True, help="JSON file to write")
    args = parser.parse_args(argv)
    check_output_file(args.output)
    names = args.only or list(SECTIONS)
    results = {}
    # An empty file (e.g. just created by the caller) counts as a new one.
    if args.only and args.output.is_file() and args.output.read_text().strip():
        results = parse_json_object(
            args.output.read_text(),
            f"--output {args.output}",
            "--only keeps the file's other sections: fix or remove it",
        )
    for name in names:
        print(f"[bench] {name} ...", flush=True)
        section = SECTIONS[name]()
        # Each section records the CPU it ran on: with --only, sections of one file may come
        # from different machines (bf16 native or emulated changes the N2M figures 2-5x).
        results[name] = {**section, "cpu": cpu_info()}
        print(json.dumps({name: section}, indent=2), flush=True)
    results["machine"] = machine_info()
    write_json(args.output, results)
    print(f"wrote {args.output}")
    return 0


if __name__ == "__main__":
    raise SystemExit(run_main(main))
