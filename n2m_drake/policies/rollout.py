"""One rollout: ``rollout(task, policy, X_WB_start, seed) -> Outcome``.

A trial is a pure function of (task, policy, start pose, seed): the seed fixes
the scene randomization (the station is built for it), the task's reset and the
execution noise. The rollout ends with success, a detected failure (object
dropped, collision, start pose in collision, simulator error) or a timeout —
always as a recorded :class:`Outcome`, never as an exception.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder, EventStatus

from n2m_drake.control.base import wrap_angle
from n2m_drake.control.diff_ik import TcpKinematics
from n2m_drake.policies.controller import POLICY_PERIOD_S, PolicyController
from n2m_drake.policies.demos import Episode
from n2m_drake.station import build_station
from n2m_drake.tasks.base import Task
from n2m_drake.tasks.regions import REGIONS, TASK_AREA, offset_pose, sample_region, target_in_view

RESET_STREAM = 2
NOISE_STREAM = 3
START_STREAM = 4


@dataclass(frozen=True)
class StartPose:
    """Where a trial starts, resolved against the trial's (randomized) scene.

    One of: ``world`` — a fixed world pose; otherwise an ``offset`` (dx, dy in
    the frame of reference pose ``reference``, dyaw) — optionally with the yaw
    replaced by "facing the target" plus dyaw (``face_target``); or a uniform
    draw from the named ``region`` (collection, reachability, task_area)
    around the reference pose, using the trial's seed.
    """

    world: tuple[float, float, float] | None = None
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    reference: int = 0
    face_target: bool = False
    region: str | None = None

    def resolve(self, references: np.ndarray, p_WTarget: np.ndarray, seed: int) -> np.ndarray:
        if self.world is not None:
            return np.asarray(self.world, dtype=float)
        X_WRef = references[self.reference % len(references)]
        if self.region is not None:
            rng = np.random.default_rng([seed, START_STREAM])
            region = REGIONS[self.region]
            accept = target_in_view(p_WTarget) if region.name == "task_area" else None
            return sample_region(region, X_WRef, rng, 1, p_WTarget=p_WTarget, accept=accept)[0]
        pose = offset_pose(X_WRef, *self.offset)
        if self.face_target:
            d = np.asarray(p_WTarget[:2]) - pose[:2]
            pose[2] = wrap_angle(np.arctan2(d[1], d[0]) + self.offset[2])
        return pose


@dataclass
class Outcome:
    """The result of one trial (JSON-serializable via ``to_dict``)."""

    success: bool
    reason: str | None
    seed: int
    X_WB_start: list[float]
    sim_time_s: float
    wall_time_s: float
    policy_steps: int
    X_WB_reference: list[list[float]] = field(default_factory=list)
    #: Wall time of the simulation itself (build, reset and start hook excluded).
    sim_wall_time_s: float = 0.0
    episode: Episode | None = None
    #: What ``rollout(start_hook=...)`` returned at the start pose (e.g. the scene cloud).
    start_data: Any = None

    def to_dict(self) -> dict:
        d = asdict(replace(self, episode=None, start_data=None))
        d.pop("episode")
        d.pop("start_data")
        return d


def build_rollout(
    task: Task,
    policy,
    seed: int,
    *,
    overrides: str | None = None,
    layout: str | None = None,
    **controller_kw,
):
    """Builds station + policy controller for one trial; returns (station, controller, diagram).
    ``layout``: the scene of another scenario that runs the task (`Task.scenario`)."""
    scenario = task.scenario(seed, overrides, layout)
    # Rollouts capture head-camera clouds on demand; no 10 Hz streaming cost.
    scenario.head_camera.fps = 0.0
    station = build_station(scenario)
    builder = DiagramBuilder()
    station_system = builder.AddSystem(station.diagram)
    kinematics = TcpKinematics(station.plant, station.arm_instance, station.base_instance)
    camera = scenario.policy_camera
    controller = builder.AddNamedSystem(
        "policy_controller",
        PolicyController(
            policy,
            kinematics,
            scenario.robot.arm.home_q,
            image_shape=(camera.height, camera.width),
            gripper_start_width_m=scenario.robot.arm.gripper_start_width_m,
            privileged_fn=lambda poses, X_WB: task.privileged_observation(station, poses, X_WB),
            **controller_kw,
        ),
    )
    connect_policy_controller(builder, station_system, controller, camera.name)
    diagram = builder.Build()
    return station, controller, diagram


def connect_policy_controller(builder, station_system, controller, camera_name: str) -> None:
    """Wires a policy controller to the station: the policy camera, arm, gripper, base and
    body poses in; the arm and gripper commands out."""
    for src, dst in (
        (f"{camera_name}.rgb_image", "image"),
        ("arm.position_measured", "arm.position_measured"),
        ("gripper.position_measured", "gripper.position_measured"),
        ("base.pose_measured", "base.pose_measured"),
        ("plant.body_poses", "body_poses"),
    ):
        builder.Connect(station_system.GetOutputPort(src), controller.GetInputPort(dst))
    for port in ("arm.position_command", "gripper.position_command"):
        builder.Connect(controller.GetOutputPort(port), station_system.GetInputPort(port))


def place_robot(task: Task, station, context, X_WB, seed: int | None) -> None:
    """Stands the base at `X_WB` and resets the task's state as trial `seed` does (drawer and
    door openings, the box in the hand for drop: drawn from the same seeded stream); with
    ``seed=None`` only the base moves."""
    station.set_base_pose(context, X_WB)
    if seed is not None:
        task.reset(station, context, np.random.default_rng([seed, RESET_STREAM]))


#: How `task_area_poses` accepts a navigation end pose, recorded with the results drawn from
#: it (a run drawn under another rule stands the robot elsewhere: its trials are other trials).
NAVIGATION_RULE = "head_camera_sees_target"


def task_area_poses(
    task: Task,
    station,
    context,
    rng: np.random.Generator,
    num: int,
    reference: int = 0,
    seed: int | None = None,
) -> np.ndarray:
    """`num` base poses drawn like navigation end poses: uniform in the task area (design §3:
    2 × 2 m, ±30°) around reference pose `reference`, the robot free of the scene (the
    simulator's geometry) and the target seen by the head camera (`Station.target_visibility`:
    in the image and not hidden by the scene or by the robot's own arm, the rule the training
    viewpoints pass; a bearing test alone let the arm hide the box from close up). With
    `seed`, the task state is reset at each candidate as trial `seed` would be (`place_robot`:
    for drop the box moves with the hand); without, only the base moves. The context is left
    untouched."""
    references = task.reference_poses(station, context)
    X_WRef = references[reference % len(references)]
    scratch = context.Clone()
    if seed is not None:
        # The target where trial `seed`'s task state puts it: a drawer's or door's handle
        # moves with its opening (5-10 cm from the default state's).
        place_robot(task, station, scratch, X_WRef, seed)
    p_WTarget = task.target_position(station, scratch)
    in_view = target_in_view(p_WTarget)

    def free(poses: np.ndarray) -> np.ndarray:
        keep = in_view(poses)
        for i in np.flatnonzero(keep):
            place_robot(task, station, scratch, poses[i], seed)
            keep[i] = (
                start_in_collision(station, scratch) is None
                and station.target_visibility(scratch, p_WTarget) is None
            )
        return keep

    return sample_region(TASK_AREA, X_WRef, rng, num, p_WTarget=p_WTarget, accept=free)


def start_in_collision(station, context) -> str | None:
    """Names a penetration between the robot and the scene at the start, if any."""
    query = station.diagram.GetOutputPort("query_object").Eval(
        station.diagram.GetMyContextFromRoot(context)
    )
    inspector = query.inspector()
    plant = station.plant
    robot = {station.base_instance, station.arm_instance}
    for pair in query.ComputePointPairPenetration():
        bodies = [plant.GetBodyFromFrameId(inspector.GetFrameId(g)) for g in (pair.id_A, pair.id_B)]
        in_robot = [b.model_instance() in robot for b in bodies]
        if in_robot[0] != in_robot[1]:
            return f"start_in_collision:{bodies[0].name()}-{bodies[1].name()}"
    return None


def rollout(
    task: Task,
    policy,
    start: StartPose | np.ndarray,
    seed: int,
    *,
    record: bool = False,
    action_noise_m: float = 0.0,
    overrides: str | None = None,
    layout: str | None = None,
    start_hook: Callable[[Any, Any], Any] | None = None,
) -> Outcome:
    """Runs ``policy`` for ``task`` from ``start`` (a StartPose or a world pose) with ``seed``.

    ``start_hook(station, context)``, if given, runs once the base is at the start pose and the
    task is reset, before the first step; its return value is ``Outcome.start_data`` (N2M data
    collection captures the scene cloud there). ``layout``: see `build_rollout`.
    """
    t_wall = time.perf_counter()
    if not isinstance(start, StartPose):
        start = StartPose(world=tuple(float(v) for v in start))
    policy.reset()
    station, controller, diagram = build_rollout(
        task,
        policy,
        seed,
        overrides=overrides,
        layout=layout,
        record=record,
        action_noise_m=action_noise_m,
        noise_seed=int(np.random.default_rng([seed, NOISE_STREAM]).integers(2**31)),
    )
    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    references = task.reference_poses(station, context)
    X_WB_start = start.resolve(references, task.target_position(station, context), seed)
    place_robot(task, station, context, X_WB_start, seed)
    start_data = start_hook(station, context) if start_hook is not None else None
    monitor = task.make_monitor(station, context)
    status = {"reason": start_in_collision(station, context), "success": False}

    def on_step(ctx):
        # Check at each policy step (the monitor's own clocks use sim time).
        k = round(ctx.get_time() / POLICY_PERIOD_S)
        if (
            abs(ctx.get_time() - k * POLICY_PERIOD_S)
            > 0.5 * station.scenario.plant_config.time_step
        ):
            return EventStatus.Succeeded()
        result = monitor.check(ctx)
        if result.done:
            status.update(reason=result.reason, success=result.success)
            return EventStatus.ReachedTermination(None, result.reason or "success")
        return EventStatus.Succeeded()

    t_sim = time.perf_counter()
    if status["reason"] is None:
        simulator.set_monitor(on_step)
        try:
            simulator.Initialize()
            simulator.AdvanceTo(task.timeout_s + 1.0)
            if not status["success"] and status["reason"] is None:
                status["reason"] = "timeout"
        except RuntimeError as e:  # e.g. a diverging contact solve
            status.update(reason=f"simulation_error:{str(e).splitlines()[0][:120]}", success=False)
    sim_wall_time_s = time.perf_counter() - t_sim

    episode = None
    if record and controller.log:
        images, proprio, actions = zip(*controller.log, strict=True)
        have_images = all(im is not None for im in images)
        episode = Episode(
            images=np.stack(images) if have_images else np.zeros((len(actions), 1, 1, 3), np.uint8),
            proprio=np.stack(proprio),
            actions=np.stack(actions),
            X_WB=X_WB_start,
            seed=seed,
            success=bool(status["success"]),
        )
    return Outcome(
        success=bool(status["success"]),
        reason=status["reason"],
        seed=int(seed),
        X_WB_start=[float(v) for v in X_WB_start],
        sim_time_s=float(context.get_time()),
        wall_time_s=time.perf_counter() - t_wall,
        policy_steps=controller.policy_steps,
        X_WB_reference=[[float(v) for v in r] for r in references],
        sim_wall_time_s=sim_wall_time_s,
        episode=episode,
        start_data=start_data,
    )
