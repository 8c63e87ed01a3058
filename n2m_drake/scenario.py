"""Typed scenarios: one YAML document describes one run.

A :class:`Scenario` is a dataclass tree loaded with Drake's ``yaml_load_typed``
from ``diagrams/<task>.yaml``, optionally layered with a ``--scenario_text``
override string (the pattern of ``manipulation/station.py``). Drake's own config
structs are reused where they exist (``MultibodyPlantConfig``, ``CameraConfig``,
``ModelDirective``); our own additions are plain dataclasses whose docstrings
document every field.

Loading fails fast with a :class:`ScenarioError` that names the offending field:
unknown keys, bad tags, wrong scalar types, out-of-range values and model files
that cannot be resolved.
"""

import math
import typing
from dataclasses import dataclass, field
from pathlib import Path

from pydrake.common.schema import Transform
from pydrake.common.yaml import yaml_load_typed
from pydrake.geometry import LightParameter, RenderEngineVtkParams
from pydrake.multibody.parsing import ModelDirective
from pydrake.multibody.plant import MultibodyPlantConfig
from pydrake.systems.sensors import CameraConfig

from n2m_drake.cli import UserError
from n2m_drake.paths import repo_path
from n2m_drake.planning.config import BasePlannerConfig
from n2m_drake.predictors.config import N2M, MobiPi, PredictorConfig, Stay
from n2m_drake.sequence.config import SequenceConfig, sequence_problems
from n2m_drake.yaml_schema import precheck_yaml

TASKS = ("pick", "drop", "close_drawer", "close_door", "pick_drop")
ARM_NUM_JOINTS = 7


class ScenarioError(UserError, ValueError):
    """A scenario could not be loaded; the message names the field and the fix."""


@dataclass
class BaseConfig:
    """The holonomic planar base (joints ``base_x``, ``base_y``, ``base_theta``).

    Attributes:
        start_pose: initial base pose [x_m, y_m, theta_rad] in the world frame.
        kp: implicit-PD stiffness per base joint [N/m, N/m, N·m/rad].
        kd: implicit-PD damping per base joint [N·s/m, N·s/m, N·m·s/rad].
        max_speed_mps: the set-point governor moves the reference toward the
            command no faster than this (m/s, per axis).
        max_yaw_rate_radps: same for the yaw reference (rad/s).
        control_period_s: update period of the set-point governor.
    """

    start_pose: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    kp: list[float] = field(default_factory=lambda: [20000.0, 20000.0, 8000.0])
    kd: list[float] = field(default_factory=lambda: [4000.0, 4000.0, 1200.0])
    max_speed_mps: float = 0.6
    max_yaw_rate_radps: float = 1.2
    control_period_s: float = 0.01


@dataclass
class ArmConfig:
    """The Franka Panda arm and its two-finger gripper.

    Attributes:
        home_q: the fixed home configuration (7 joint angles, rad) at which every
            manipulation starts, so the policy's preference lives in SE(2).
        kp, kd: implicit-PD gains per arm joint.
        gripper_kp, gripper_kd: implicit-PD gains of each finger joint.
        gripper_start_width_m: initial opening between the fingers (0 … 0.08 m).
    """

    home_q: list[float] = field(
        default_factory=lambda: [0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785]
    )
    kp: list[float] = field(default_factory=lambda: [600.0] * 4 + [300.0] * 3)
    kd: list[float] = field(default_factory=lambda: [60.0] * 4 + [30.0] * 3)
    gripper_kp: float = 1000.0
    gripper_kd: float = 40.0
    gripper_start_width_m: float = 0.08


@dataclass
class RobotConfig:
    """The mobile manipulator: base model, arm model and where the arm is mounted.

    Attributes:
        base_model: URL of the planar base SDF (model instance ``mobile_base``).
        arm_model: URL of the Panda URDF (model instance ``panda``).
        arm_mount_frame: frame on the base to which ``panda_link0`` is welded.
        base: base joints, gains and set-point governor.
        arm: arm home configuration and gains.
    """

    base_model: str = "package://n2m_models/robot/mobile_base.sdf"
    arm_model: str = "package://n2m_models/panda/panda_arm_hand.urdf"
    arm_mount_frame: str = "mobile_base::arm_mount"
    base: BaseConfig = field(default_factory=BaseConfig)
    arm: ArmConfig = field(default_factory=ArmConfig)


@dataclass
class PoseRandomization:
    """Seeded uniform perturbation of one scene model's nominal pose.

    Applies to the ``add_weld`` directive whose child belongs to ``model`` (the
    weld's ``X_PC``), or to the model's ``default_free_body_pose`` entries (free
    objects). Offsets are expressed in the nominal pose's parent frame; the yaw
    is a rotation about the child's own origin, about the parent's z axis.

    Attributes:
        model: model instance name as used in the scene directives.
        x_m, y_m: [low, high] offset ranges in metres.
        yaw_deg: [low, high] yaw offset range in degrees.
    """

    model: str = ""
    x_m: list[float] = field(default_factory=lambda: [0.0, 0.0])
    y_m: list[float] = field(default_factory=lambda: [0.0, 0.0])
    yaw_deg: list[float] = field(default_factory=lambda: [0.0, 0.0])


@dataclass
class AppearanceRandomization:
    """Seeded colours of one scene model (`n2m_drake.scene.apply_appearance`): each distinct
    diffuse colour of the model's visual geometries is replaced by one drawn uniformly in
    HSV within these ranges (parts that shared a colour keep sharing one). Only drawn when
    ``Scenario.appearance_seed`` is set; otherwise the model keeps its own colours.

    Attributes:
        model: model instance name as used in the scene directives.
        hue, saturation, value: [low, high] ranges within [0, 1] (hue 0 and 1 are both red).
    """

    model: str = ""
    hue: list[float] = field(default_factory=lambda: [0.0, 1.0])
    saturation: list[float] = field(default_factory=lambda: [0.0, 0.7])
    value: list[float] = field(default_factory=lambda: [0.25, 0.95])


@dataclass
class PerceptionConfig:
    """How the station builds the scene cloud S (`Station.capture_stitched_cloud`).

    The filters before the network are not set here: N2M inference takes the voxel size and
    point count from the checkpoint (they must match its training samples) and the outlier
    and occupancy settings from `n2m.inference.InferenceConfig`.

    Attributes:
        num_captures: captures stitched at the navigation pose; the robot turns
            in place by 360/num_captures degrees between them.
        stitch_voxel_m: voxel size of the stitched scene cloud S.
    """

    num_captures: int = 4
    stitch_voxel_m: float = 0.01


@dataclass
class Scenario:
    """Everything that defines one run; a trial is a pure function of (scenario, seed).

    Attributes:
        task: one of ``pick``, ``drop``, ``close_drawer``, ``close_door``,
            ``pick_drop``.
        seed: seeds every random draw of the run (scene randomization included).
        directives: the scene (room, furniture, objects) as Drake model
            directives; the robot is added by the station from ``robot``.
        randomization: seeded pose perturbations of scene models (the layout).
        layout_seed: seeds the layout instead of ``seed`` (None: ``seed``), so a layout can
            be kept while everything else of a trial changes.
        appearance: seeded colours of scene models, drawn only with ``appearance_seed``.
        appearance_seed: seeds the colours of ``appearance``'s models (None: their own
            colours, unchanged).
        plant_config: Drake's MultibodyPlantConfig (time step, contact model).
        robot: the mobile manipulator.
        head_camera: Drake's CameraConfig of the RGB-D head camera; ``X_PB`` is
            relative to a frame of the robot (``base_frame``), and
            ``renderer_class`` may carry ``RenderEngineVtkParams`` (lights).
            ``fps`` > 0 streams images at that rate; 0 renders on demand only.
        policy_camera: Drake's CameraConfig of the learned policies' RGB camera.
        perception: point-cloud stitching, filtering and occupancy settings.
        predictor: which base-pose predictor decides where to stand, by YAML
            tag: ``!N2M {checkpoint: …}``, ``!Reachability {}``, ``!Oracle {}``,
            ``!MobiPi {}``, ``!Heuristic {}`` or ``!Stay {}`` (the default). A task
            with several stages (pick_drop) names one per stage in ``sequence``.
        planner: the OMPL base planner (``n2m_drake.planning.config``).
        sequence: the stages and how the sequencer runs them
            (``n2m_drake.sequence.config``).
        simulation_duration_s: how long ``simulate`` runs.
        target_realtime_rate: simulator pacing; 0 runs as fast as possible.
    """

    task: str = "pick"
    seed: int = 0
    directives: list[ModelDirective] = field(default_factory=list)
    randomization: list[PoseRandomization] = field(default_factory=list)
    layout_seed: int | None = None
    appearance: list[AppearanceRandomization] = field(default_factory=list)
    appearance_seed: int | None = None
    plant_config: MultibodyPlantConfig = field(default_factory=lambda: default_plant_config())
    robot: RobotConfig = field(default_factory=RobotConfig)
    head_camera: CameraConfig = field(default_factory=lambda: default_head_camera())
    policy_camera: CameraConfig = field(default_factory=lambda: default_policy_camera())
    perception: PerceptionConfig = field(default_factory=PerceptionConfig)
    predictor: PredictorConfig = field(default_factory=Stay)
    planner: BasePlannerConfig = field(default_factory=BasePlannerConfig)
    sequence: SequenceConfig = field(default_factory=SequenceConfig)
    simulation_duration_s: float = 2.0
    target_realtime_rate: float = 0.0


def default_plant_config() -> MultibodyPlantConfig:
    """SAP + point contact at 2 ms: holds a friction grasp of the light box (design §10 measured
    the grasp at 1 ms; at 2 ms the experts and the task tests still hold it, and a rollout
    runs ~2.2× faster — collection is the pipeline's bottleneck). TAMSI at 2 ms diverged."""
    return MultibodyPlantConfig(
        time_step=0.002, contact_model="point", discrete_contact_approximation="sap"
    )


def default_head_camera() -> CameraConfig:
    """The design's head camera (§2): 320×240, fx = fy = 100.7, (cx, cy) = (160, 120).

    Mounted on the base's mast frame, looking along the base's +x axis and
    pitched 25° down; rendered by RenderEngineVtk with world-fixed lights so
    that colours agree between captures taken from different poses.
    """
    X_PB = Transform()
    X_PB.base_frame = "mobile_base::head_camera_mount"
    X_PB.set_rotation_rpy_deg([-115.0, 0.0, -90.0])
    lights = [
        LightParameter(type="directional", frame="world", direction=d, intensity=i)
        for d, i in (([0.3, 0.2, -1.0], 0.8), ([-0.4, -0.3, -0.6], 0.4))
    ]
    return CameraConfig(
        name="head_camera",
        width=320,
        height=240,
        focal=CameraConfig.FocalLength(x=100.7, y=100.7),
        center_x=160.0,
        center_y=120.0,
        z_near=0.1,
        z_far=6.0,
        clipping_near=0.05,
        clipping_far=20.0,
        fps=10.0,
        rgb=True,
        depth=True,
        label=True,
        X_PB=X_PB,
        renderer_name="vtk",
        renderer_class=RenderEngineVtkParams(lights=lights),
    )


def default_policy_camera() -> CameraConfig:
    """The learned policies. camera: 96×96 RGB, 60° field of view, on the mast.

    It sits on the mast's side at (−0.05, 0.25, 1.05) m in the base frame
    (beside the arm: a camera straight behind the hand loses the object),
    looks 27° down and 15° inward at the workspace in front of the base.
    ``fps = 0``: the policy controller renders it at its own 10 Hz tick.
    """
    X_PB = Transform()
    X_PB.base_frame = "mobile_base::head_camera_mount"
    X_PB.translation = [0.15, 0.10, -0.25]
    X_PB.set_rotation_rpy_deg([-117.0, 0.0, -105.0])
    focal = 48.0 / math.tan(math.radians(30.0))
    return CameraConfig(
        name="policy_camera",
        width=96,
        height=96,
        focal=CameraConfig.FocalLength(x=focal, y=focal),
        center_x=48.0,
        center_y=48.0,
        z_near=0.1,
        z_far=6.0,
        clipping_near=0.05,
        clipping_far=20.0,
        fps=0.0,
        rgb=True,
        depth=False,
        label=False,
        X_PB=X_PB,
        renderer_name="vtk",
        renderer_class=default_head_camera().renderer_class,
    )


# ----------------------------------------------------------------------------
# Loading.


def load_scenario(*, filename: str | Path | None = None, data: str | None = None) -> Scenario:
    """Loads a Scenario from a YAML file, then layers the YAML string ``data``.

    Either argument may be omitted; with neither, the defaults are returned.
    The result is validated (see :func:`validate_scenario`).
    """
    scenario = Scenario()
    for source, kwargs in (
        (f"scenario file {filename}", {"filename": str(filename)} if filename else None),
        ("--scenario_text", {"data": data} if data else None),
    ):
        if kwargs is None:
            continue
        if "filename" in kwargs and not Path(filename).is_file():
            found = "is a folder" if Path(filename).is_dir() else "does not exist"
            raise ScenarioError(f"{source} {found} (the scenarios are diagrams/*.yaml)")
        raw_text = Path(filename).read_text() if "filename" in kwargs else data
        precheck_yaml(raw_text, Scenario, source, ScenarioError)
        try:
            scenario = yaml_load_typed(
                schema=Scenario, defaults=scenario, retain_map_defaults=True, **kwargs
            )
        except Exception as e:  # Drake raises RuntimeError/ValueError/TypeError.
            raise ScenarioError(f"{source}: {e}") from e
    validate_scenario(scenario)
    return scenario


def scenario_to_yaml(scenario: Scenario) -> str:
    """Serializes the resolved scenario (written into every run directory)."""
    from pydrake.common.yaml import yaml_dump_typed

    return yaml_dump_typed(scenario)


def validate_scenario(scenario: Scenario) -> None:
    """Checks values that types alone cannot; raises ScenarioError naming the field."""

    def fail(field_name: str, message: str) -> typing.NoReturn:
        raise ScenarioError(f"scenario field '{field_name}': {message}")

    if scenario.task not in TASKS:
        fail("task", f"unknown task {scenario.task!r}; choose one of {', '.join(TASKS)}")
    base, arm = scenario.robot.base, scenario.robot.arm
    for name, values, n in (
        ("robot.base.start_pose", base.start_pose, 3),
        ("robot.base.kp", base.kp, 3),
        ("robot.base.kd", base.kd, 3),
        ("robot.arm.home_q", arm.home_q, ARM_NUM_JOINTS),
        ("robot.arm.kp", arm.kp, ARM_NUM_JOINTS),
        ("robot.arm.kd", arm.kd, ARM_NUM_JOINTS),
    ):
        if len(values) != n:
            fail(name, f"expected {n} values, got {len(values)}")
        if not all(math.isfinite(v) for v in values):
            fail(name, f"values must be finite, got {values}")
    for name, value in (
        ("robot.base.max_speed_mps", base.max_speed_mps),
        ("robot.base.max_yaw_rate_radps", base.max_yaw_rate_radps),
        ("robot.base.control_period_s", base.control_period_s),
        ("plant_config.time_step", scenario.plant_config.time_step),
        ("perception.stitch_voxel_m", scenario.perception.stitch_voxel_m),
    ):
        if not (value > 0 and math.isfinite(value)):
            fail(name, f"must be positive, got {value}")
    if not 0.0 <= arm.gripper_start_width_m <= 0.08:
        fail("robot.arm.gripper_start_width_m", "must lie in [0, 0.08] m")
    if scenario.perception.num_captures < 1:
        fail("perception.num_captures", "must be at least 1")
    if scenario.simulation_duration_s < 0:
        fail("simulation_duration_s", "must be non-negative")
    if scenario.plant_config.discrete_contact_approximation != "sap":
        # Implicit PD actuation (our base and arm controllers) needs SAP.
        fail("plant_config.discrete_contact_approximation", "must be 'sap'")
    for name in ("head_camera", "policy_camera"):
        if getattr(scenario, name).fps < 0:
            fail(f"{name}.fps", "must be non-negative (0 renders on demand only)")
    if not scenario.head_camera.label:
        fail("head_camera.label", "must be true: the point cloud masks the robot by label")

    from n2m_drake.models import resolve_url  # local: keeps scenario import light

    urls = [("robot.base_model", scenario.robot.base_model)]
    urls.append(("robot.arm_model", scenario.robot.arm_model))
    urls += [
        (f"directives[{i}].add_model.file", d.add_model.file)
        for i, d in enumerate(scenario.directives)
        if d.add_model
    ]
    for name, url in urls:
        try:
            resolve_url(url)
        except FileNotFoundError as e:
            fail(name, str(e))

    if isinstance(scenario.predictor, MobiPi) and not scenario.predictor.demos:
        fail(
            "predictor.demos",
            "!MobiPi scores views against the policy's training observations: pass its demo "
            "directory, e.g. !MobiPi {demos: outputs/demos/pick}",
        )
    if isinstance(scenario.predictor, N2M):
        if not scenario.predictor.checkpoint:
            fail("predictor.checkpoint", "!N2M needs a checkpoint path")
        path = repo_path(scenario.predictor.checkpoint)
        if not path.is_file():
            fail("predictor.checkpoint", f"checkpoint not found at {path}")

    for name, problem in scenario.planner.validate():
        fail(f"planner.{name}", problem)
    for name, problem in sequence_problems(scenario, [t for t in TASKS if t != "pick_drop"]):
        fail(name, problem)

    model_names = {d.add_model.name for d in scenario.directives if d.add_model}
    for name, entries, attrs, bounds in (
        ("randomization", scenario.randomization, ("x_m", "y_m", "yaw_deg"), None),
        ("appearance", scenario.appearance, ("hue", "saturation", "value"), (0.0, 1.0)),
    ):
        for i, entry in enumerate(entries):
            if entry.model not in model_names:
                fail(
                    f"{name}[{i}].model",
                    f"no scene model named {entry.model!r} (scene models: {sorted(model_names)})",
                )
            lo, hi = bounds or (-math.inf, math.inf)
            for attr in attrs:
                lo_hi = getattr(entry, attr)
                if len(lo_hi) != 2 or not lo <= lo_hi[0] <= lo_hi[1] <= hi:
                    within = f" in [{lo:g}, {hi:g}]" if bounds else ""
                    fail(f"{name}[{i}].{attr}", f"expected [low, high]{within}, got {lo_hi}")
