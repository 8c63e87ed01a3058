"""Simulate a scenario and write a self-describing run directory.

Example::

    python -m n2m_drake.simulate --scenario_file diagrams/pick.yaml --duration 2 \\
        --output_dir outputs --meshcat_html

writes ``outputs/<date>/<time>_<task>_simulate_s<seed>/`` with ``scenario.yaml``,
``metrics.json``, the stitched scene cloud ``cloud.npz`` and optionally
``meshcat.html`` (a self-contained recording).
"""

from __future__ import annotations

import argparse
import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pydrake.geometry import Meshcat
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import Adder, ConstantVectorSource, Sine

from n2m_drake.cli import check_output_dir, nonneg_float, run_main
from n2m_drake.perception.cloud import PointCloudXYZRGB
from n2m_drake.runs import make_run_dir, write_atomic, write_json
from n2m_drake.scenario import Scenario, load_scenario, scenario_to_yaml
from n2m_drake.station import Station, build_station

# Joint-space wave used to exercise the arm (amplitudes in rad on joints 1, 2, 4).
WAVE_AMPLITUDE_RAD = np.array([0.4, 0.25, 0.0, 0.3, 0.0, 0.0, 0.0])
WAVE_FREQUENCY_RADPS = 2.0


@dataclass
class SimulationResult:
    """What one simulation produced; ``metrics`` is what ``metrics.json`` holds."""

    station: Station
    metrics: dict
    run_dir: Path | None


def recording_meshcat() -> Meshcat:
    """A Meshcat that records for ``meshcat.html`` without announcing its server: the tool
    exits once the file is written, so there is nothing to connect to."""
    logger = logging.getLogger("drake")
    level = logger.level
    logger.setLevel(logging.WARNING)  # Drake logs "Meshcat listening ..." at INFO.
    try:
        return Meshcat()
    finally:
        logger.setLevel(level)


def add_arm_wave(builder: DiagramBuilder, station_system, home_q) -> None:
    """Drives ``arm.position_command`` with home_q + a slow sinusoid (the 'arm moving' load)."""
    home = builder.AddNamedSystem("arm_home", ConstantVectorSource(np.asarray(home_q)))
    n = len(home_q)
    sine = builder.AddNamedSystem(
        "arm_wave",
        Sine(WAVE_AMPLITUDE_RAD, np.full(n, WAVE_FREQUENCY_RADPS), np.zeros(n)),
    )
    adder = builder.AddNamedSystem("arm_command", Adder(2, n))
    builder.Connect(home.get_output_port(), adder.get_input_port(0))
    builder.Connect(sine.get_output_port(0), adder.get_input_port(1))
    builder.Connect(adder.get_output_port(), station_system.GetInputPort("arm.position_command"))


def simulate(
    scenario: Scenario,
    *,
    duration_s: float | None = None,
    output_dir: str | Path | None = None,
    arm_motion: str = "hold",
    meshcat_html: bool = False,
    label: str = "simulate",
) -> SimulationResult:
    """Builds the station, holds the base at its start pose, simulates and records.

    ``arm_motion`` is ``hold`` (home configuration) or ``wave``. Returns the
    metrics; with ``output_dir`` it also writes the run directory.
    """
    if arm_motion not in ("hold", "wave"):
        raise ValueError(f"arm_motion must be 'hold' or 'wave', got {arm_motion!r}")
    duration_s = scenario.simulation_duration_s if duration_s is None else duration_s
    t0 = time.perf_counter()
    meshcat = recording_meshcat() if meshcat_html else None
    station = build_station(scenario, meshcat=meshcat)
    builder = DiagramBuilder()
    station_system = builder.AddSystem(station.diagram)
    if arm_motion == "wave":
        add_arm_wave(builder, station_system, scenario.robot.arm.home_q)
    diagram = builder.Build()
    build_time_s = time.perf_counter() - t0

    simulator = Simulator(diagram)
    simulator.set_target_realtime_rate(scenario.target_realtime_rate)
    context = simulator.get_mutable_context()
    station_context = station_system.GetMyMutableContextFromRoot(context)
    station_system.GetInputPort("base.pose_command").FixValue(
        station_context, np.asarray(scenario.robot.base.start_pose)
    )
    simulator.Initialize()
    if meshcat is not None:
        station.visualizer.StartRecording(False)
    t1 = time.perf_counter()
    simulator.AdvanceTo(duration_s)
    wall_time_s = time.perf_counter() - t1

    base_pose = station.base_pose(context)
    cloud = station.capture_stitched_cloud(context)
    metrics = {
        "task": scenario.task,
        "seed": scenario.seed,
        "arm_motion": arm_motion,
        "sim_time_s": float(context.get_time()),
        "wall_time_s": wall_time_s,
        "realtime_rate": float(context.get_time()) / max(wall_time_s, 1e-9),
        "build_time_s": build_time_s,
        "base_pose_final": [float(v) for v in base_pose],
        "cloud_points": len(cloud),
        "scene_offsets": station.scene_offsets,
    }
    run_dir = None
    if output_dir is not None:
        run_dir = write_run_dir(output_dir, label, scenario, station, cloud, metrics, meshcat)
    return SimulationResult(station=station, metrics=metrics, run_dir=run_dir)


def write_run_dir(
    output_dir: str | Path,
    label: str,
    scenario: Scenario,
    station: Station,
    cloud: PointCloudXYZRGB,
    metrics: dict,
    meshcat: Meshcat | None = None,
) -> Path:
    """A new run directory ``output_dir/<date>/<time>_<task>_<label>_s<seed>/`` holding
    ``scenario.yaml``, ``cloud.npz``, ``metrics.json`` and, when `meshcat` recorded the run
    (`station.visualizer`), a self-contained ``meshcat.html``; every file written atomically."""
    run_dir = make_run_dir(output_dir, scenario.task, label, scenario.seed)
    write_atomic(run_dir / "scenario.yaml", scenario_to_yaml(scenario))
    cloud.to_npz(run_dir / "cloud.npz")
    if meshcat is not None:
        station.visualizer.StopRecording()
        station.visualizer.PublishRecording()
        write_atomic(run_dir / "meshcat.html", meshcat.StaticHtml())
    write_json(run_dir / "metrics.json", metrics)
    return run_dir


def add_scenario_args(parser: argparse.ArgumentParser) -> None:
    """The CLI flags shared by every tool that reads a scenario."""
    parser.add_argument("--scenario_file", type=Path, help="scenario YAML (diagrams/*.yaml)")
    parser.add_argument("--scenario_text", default=None, help="YAML overrides, e.g. '{seed: 3}'")
    parser.add_argument("--seed", type=int, default=None, help="overrides the scenario seed")


def scenario_from_args(args) -> Scenario:
    """Loads --scenario_file, layers --scenario_text, then applies --seed."""
    scenario = load_scenario(filename=args.scenario_file, data=args.scenario_text)
    if args.seed is not None:
        scenario.seed = args.seed
    return scenario


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m n2m_drake.simulate",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_scenario_args(parser)
    parser.add_argument("--duration", type=nonneg_float, default=None, help="simulated seconds")
    parser.add_argument("--output_dir", type=Path, default=Path("outputs"))
    parser.add_argument("--arm_motion", choices=("hold", "wave"), default="hold")
    parser.add_argument("--meshcat_html", action="store_true", help="write meshcat.html")
    args = parser.parse_args(argv)
    if args.scenario_file is None:
        parser.error("--scenario_file is required")
    check_output_dir(args.output_dir)
    result = simulate(
        scenario_from_args(args),
        duration_s=args.duration,
        output_dir=args.output_dir,
        arm_motion=args.arm_motion,
        meshcat_html=args.meshcat_html,
    )
    m = result.metrics
    print(
        f"simulated {m['sim_time_s']:.2f} s in {m['wall_time_s']:.2f} s "
        f"(real-time rate {m['realtime_rate']:.2f}); {m['cloud_points']} cloud points"
    )
    print(f"run directory: {result.run_dir}")
    if args.meshcat_html:
        print(f"recording: {result.run_dir / 'meshcat.html'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(run_main(main))
