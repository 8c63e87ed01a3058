"""One trial of a sequence: ``run_trial(scenario) -> metrics dict`` (a pure function of the
scenario and its seed; every failure is an outcome in the metrics, never an exception)."""

from __future__ import annotations

import time

import numpy as np
from pydrake.geometry import Meshcat
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import EventStatus

from n2m_drake.perception.occupancy import OccupancyGrid
from n2m_drake.policies.rollout import start_in_collision
from n2m_drake.scenario import Scenario
from n2m_drake.sequence.builder import build_sequence
from n2m_drake.sequence.core import TERMINAL, Mode

START_STREAM = 4
RESET_STREAM = 2
START_TRIES = 30
# Simulated seconds a stage may take beyond its navigate + reposition + task timeouts.
STAGE_SLACK_S = 10.0


def draw_start_pose(sequence, context, rng: np.random.Generator) -> np.ndarray:
    """The trial's start: uniform in ``sequence.start_area_m`` (any yaw), clear of the scene
    (no penetration) and free in the grid of the stitched view from there, or the scenario's
    start pose when no area is set or none of `START_TRIES` draws is free."""
    station = sequence.station
    area = station.scenario.sequence.start_area_m
    default = np.asarray(station.scenario.robot.base.start_pose, float)
    if not area:
        return default
    planner = sequence.sequencer.planner
    scratch = context.Clone()
    for _ in range(START_TRIES):
        pose = rng.uniform([area[0], area[2], -np.pi], [area[1], area[3], np.pi])
        station.set_base_pose(scratch, pose)
        if start_in_collision(station, scratch) is not None:
            continue
        grid = OccupancyGrid.from_cloud(station.capture_stitched_cloud(scratch))
        if planner.checker(grid).is_free(*pose):
            return pose
    return default


def run_trial(scenario: Scenario, *, meshcat: Meshcat | None = None) -> dict:
    """Builds the sequence for ``scenario``, runs it to DONE or FAILED, returns the metrics:
    overall ``success``, the per-stage records (outcome, the mode that failed and why,
    simulated time per mode, wall time of perception / prediction / planning, poses, plans,
    robot–scene contacts while the base moved), start pose, times."""
    t_wall = time.perf_counter()
    sequence = build_sequence(scenario, meshcat=meshcat)
    build_s = time.perf_counter() - t_wall
    station, sequencer = sequence.station, sequence.sequencer
    simulator = Simulator(sequence.diagram)
    context = simulator.get_mutable_context()
    seq_context = sequencer.GetMyMutableContextFromRoot(context)
    start = draw_start_pose(sequence, context, np.random.default_rng([scenario.seed, START_STREAM]))
    station.set_base_pose(context, start)
    sequencer.set_start(seq_context, start)
    sequence.tasks[0].reset(station, context, np.random.default_rng([scenario.seed, RESET_STREAM]))

    def monitor(root_context):
        if sequencer.mode(sequencer.GetMyContextFromRoot(root_context)) in TERMINAL:
            return EventStatus.ReachedTermination(sequencer, "sequence ended")
        return EventStatus.Succeeded()

    simulator.set_monitor(monitor)
    cfg = scenario.sequence
    max_time_s = sum(
        cfg.navigate_timeout_s
        + cfg.reposition_timeout_s
        + (cfg.manipulate_timeout_s or task.timeout_s)
        + STAGE_SLACK_S
        for task in sequence.tasks
    )
    if meshcat is not None:
        station.visualizer.StartRecording(False)
    error = None
    t_sim = time.perf_counter()
    try:
        simulator.Initialize()
        simulator.AdvanceTo(max_time_s)
    except RuntimeError as e:  # e.g. a diverging contact solve
        error = f"simulation_error:{str(e).splitlines()[0][:120]}"
    sim_wall_s = time.perf_counter() - t_sim
    mode = sequencer.mode(seq_context)
    records = sequencer.records(seq_context)
    if mode not in TERMINAL:
        # The simulation stopped early (error) or ran out of time: the running stage failed.
        running = next((r for r in records if r["outcome"] == "not_reached"), records[-1])
        running.update(outcome="failed", reason=error or "sequence_timeout")
    if meshcat is not None:
        station.visualizer.StopRecording()
        station.visualizer.PublishRecording()
    sim_time_s = float(context.get_time())
    return {
        "task": scenario.task,
        "seed": int(scenario.seed),
        "success": bool(mode == Mode.DONE),
        "final_mode": mode.name,
        "stages": records,
        "start_pose": [float(v) for v in start],
        "base_pose_final": [float(v) for v in station.base_pose(context)],
        "sim_time_s": sim_time_s,
        "wall_time_s": time.perf_counter() - t_wall,
        "build_s": build_s,
        "realtime_rate": sim_time_s / sim_wall_s if sim_wall_s > 0 else 0.0,
        "scene_offsets": station.scene_offsets,
    }
