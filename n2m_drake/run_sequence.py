"""The full job: ``python -m n2m_drake.run_sequence --task pick_drop``.

Until the navigate → reposition → manipulate sequencer (with the OMPL base planner) lands,
this runs the *reposition* step of the sequence's first stage with the scenario's predictor
(``diagrams/pick_drop.yaml`` ships ``!N2M`` with the pick checkpoint):

1. build the station from ``diagrams/<task>.yaml`` (seeded scene randomization);
2. stand the base at a navigation end pose: a seeded draw from the pick stage's task area
   (design §3: 2 × 2 m, ±30° around the pick reference pose) with the box in view and the
   footprint free;
3. evaluate the station's ``predictor.prediction`` port (N2M reads the head camera's cloud
   and the base pose) and command the base to ``predictor.target_pose``;
4. simulate while the base drives there (straight-line set-point governor; the planner
   replaces it), and write the run directory: ``scenario.yaml``, ``metrics.json`` (navigation
   pose, predicted pose, mixture, timings, the base's final pose), ``cloud.npz`` (the view the
   predictor saw) and optionally ``meshcat.html``.

``metrics.json`` also holds the distance of the predicted pose to the pick reference pose (a
ground-truth diagnostic, never an input).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from pydrake.geometry import Meshcat
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder

from n2m_drake.paths import DIAGRAMS_DIR
from n2m_drake.perception.occupancy import Footprint, FootprintChecker, OccupancyGrid
from n2m_drake.scenario import TASKS, load_scenario
from n2m_drake.simulate import write_run_dir
from n2m_drake.station import build_station

FIRST_STAGE = {"pick_drop": "pick"}


def navigation_end_pose(station, context, task, seed: int) -> np.ndarray:
    """A seeded task-area pose around the stage's reference, target in view, footprint free
    (checked against the stitched cloud captured at the reference pose)."""
    from n2m_drake.tasks.regions import TASK_AREA, sample_region, target_in_view

    (reference,) = task.reference_poses(station, context)[:1]
    p_target = task.target_position(station, context)
    scratch = context.Clone()
    station.set_base_pose(scratch, reference)
    grid = OccupancyGrid.from_cloud(station.capture_stitched_cloud(scratch))
    checker = FootprintChecker(grid, Footprint())
    in_view = target_in_view(p_target)

    def accept(poses):
        return in_view(poses) & checker.are_free(poses)

    rng = np.random.default_rng([seed, 7])
    return sample_region(TASK_AREA, reference, rng, 1, p_WTarget=p_target, accept=accept)[0]


def run(scenario, *, duration_s: float, output_dir: Path | None, meshcat_html: bool) -> dict:
    """Steps 1–4 of the module docstring; returns the metrics (and writes the run dir)."""
    from n2m_drake.tasks import make_task

    stage = make_task(FIRST_STAGE.get(scenario.task, scenario.task))
    # Render the head camera on demand: the predictor reads its view at the navigation pose.
    scenario.head_camera.fps = 0.0
    t0 = time.perf_counter()
    meshcat = Meshcat() if meshcat_html else None
    station = build_station(scenario, meshcat=meshcat)
    builder = DiagramBuilder()
    station_system = builder.AddSystem(station.diagram)
    diagram = builder.Build()
    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    sub = station_system.GetMyMutableContextFromRoot(context)
    nav = navigation_end_pose(station, context, stage, scenario.seed)
    station.set_base_pose(context, nav)
    p_target = stage.target_position(station, context)
    references = stage.reference_poses(station, context)
    station_system.GetInputPort("predictor.target_hint").FixValue(sub, p_target)
    station_system.GetInputPort("predictor.reference_pose_cheat").FixValue(
        sub, references.reshape(-1)
    )
    t_predict = time.perf_counter()
    prediction = station_system.GetOutputPort("predictor.prediction").Eval(sub)
    target_pose = np.array(station_system.GetOutputPort("predictor.target_pose").Eval(sub))
    predict_s = time.perf_counter() - t_predict
    cloud = station.capture_cloud(context)
    station_system.GetInputPort("base.pose_command").FixValue(sub, target_pose)
    simulator.Initialize()
    if meshcat is not None:
        station.visualizer.StartRecording(False)
    t1 = time.perf_counter()
    simulator.AdvanceTo(duration_s)
    wall_s = time.perf_counter() - t1
    final = station.base_pose(context)
    d_ref = np.linalg.norm(references[:, :2] - target_pose[:2], axis=1)
    diagnostics = prediction.diagnostics
    metrics = {
        "task": scenario.task,
        "stage": stage.name,
        "seed": scenario.seed,
        "predictor": type(scenario.predictor).__name__,
        "navigation_pose": nav.tolist(),
        "predicted_pose": target_pose.tolist(),
        "collision_free": bool(prediction.collision_free),
        "candidates_tried": int(prediction.candidates_tried),
        "predict_s": predict_s,
        "timing_ms": diagnostics.get("timing_ms"),
        "mixture_weights": np.asarray(diagnostics["weights"]).tolist()
        if "weights" in diagnostics
        else None,
        "predicted_to_reference_m": float(d_ref.min()),
        "base_pose_final": [float(v) for v in final],
        "base_error_m": float(np.linalg.norm(np.asarray(final[:2]) - target_pose[:2])),
        "sim_time_s": float(context.get_time()),
        "wall_time_s": wall_s,
        "total_time_s": time.perf_counter() - t0,
        "scene_offsets": station.scene_offsets,
    }
    if output_dir is not None:
        run_dir = write_run_dir(output_dir, "sequence", scenario, station, cloud, metrics, meshcat)
        metrics["run_dir"] = str(run_dir)
    return metrics


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m n2m_drake.run_sequence", description=__doc__)
    parser.add_argument("--task", choices=TASKS, default="pick_drop")
    parser.add_argument(
        "--scenario_file", type=Path, default=None, help="defaults to diagrams/<task>.yaml"
    )
    parser.add_argument("--scenario_text", default=None, help="YAML overrides")
    parser.add_argument("--seed", type=int, default=None)
    parser.add_argument("--duration", type=float, default=6.0, help="simulated seconds")
    parser.add_argument("--output_dir", type=Path, default=Path("outputs"))
    parser.add_argument("--meshcat_html", action="store_true")
    args = parser.parse_args(argv)

    scenario = load_scenario(
        filename=args.scenario_file or DIAGRAMS_DIR / f"{args.task}.yaml", data=args.scenario_text
    )
    if scenario.task != args.task:
        parser.error(f"scenario is for task {scenario.task!r}, not {args.task!r}")
    if args.seed is not None:
        scenario.seed = args.seed
    m = run(
        scenario,
        duration_s=args.duration,
        output_dir=args.output_dir,
        meshcat_html=args.meshcat_html,
    )
    nav, pose = np.round(m["navigation_pose"], 3), np.round(m["predicted_pose"], 3)
    print(
        f"[{m['task']}/{m['stage']}] {m['predictor']}: navigation end {nav.tolist()} -> "
        f"{pose.tolist()} (collision-free: {m['collision_free']}, "
        f"{1e3 * m['predict_s']:.0f} ms, {m['predicted_to_reference_m']:.2f} m from the "
        f"reference); base reached {np.round(m['base_pose_final'], 3).tolist()} "
        f"(error {m['base_error_m']:.3f} m) in {m['sim_time_s']:.1f} s simulated"
    )
    if "run_dir" in m:
        print(f"run directory: {m['run_dir']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
