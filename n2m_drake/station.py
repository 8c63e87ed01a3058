"""One station builder: a Scenario in, a Diagram with named ports out.

Build order follows Drake's ``hardware_sim``: plant → robot → scene directives
(with seeded randomization) → controllers → sensors → visualizers → exported
ports. The returned :class:`Station` keeps handles to the plant and the
subsystems so that experiments can set states without rewiring anything.

The station is the robot and its sensors, nothing that decides: predictors, the base
planner, policies and the sequencer are composed around it by
``n2m_drake.sequence.builder.build_sequence`` (imports run one way: station → tasks →
policies → predictors / planning → sequence).

Exported ports (stable across tasks and predictors):

==============================  ====  =========================================
port                            dir   value
==============================  ====  =========================================
``base.pose_command``           in    [x, y, θ] set-point (optional; holds)
``arm.position_command``        in    7 joint angles (optional; holds home)
``gripper.position_command``    in    finger opening width, m (optional)
``base.pose_measured``          out   [x, y, θ], θ wrapped to (−π, π]
``base.velocity_measured``      out   [ẋ, ẏ, θ̇]
``arm.position_measured``       out   7 joint angles
``arm.velocity_measured``       out   7 joint rates
``gripper.position_measured``   out   finger opening width, m
``head_camera.rgb_image``       out   ImageRgba8U, sampled at the camera fps
                                      (fps = 0: rendered when evaluated)
``head_camera.depth_image``     out   ImageDepth32F (z-depth, m)
``head_camera.label_image``     out   ImageLabel16I
``head_camera.X_WB``            out   RigidTransform of the camera body
``head_camera.point_cloud``     out   PointCloud (world frame, XYZ + RGB,
                                      the robot's pixels and those of what
                                      it holds removed)
``policy_camera.rgb_image``     out   ImageRgba8U of the policies' camera (96×96)
``plant.state``                 out   full plant state
``plant.body_poses``            out   ground-truth body poses (cheat)
``plant.contact_results``       out   ContactResults
``query_object``                out   SceneGraph QueryObject
==============================  ====  =========================================
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pydrake.geometry import (
    CollisionFilterDeclaration,
    Meshcat,
    MeshcatVisualizer,
    MeshcatVisualizerParams,
    Role,
)
from pydrake.math import RigidTransform
from pydrake.multibody.math import SpatialVelocity
from pydrake.multibody.parsing import ModelDirectives, ProcessModelDirectives
from pydrake.multibody.plant import (
    AddMultibodyPlant,
    MultibodyPlant,
)
from pydrake.multibody.tree import ModelInstanceIndex, PdControllerGains
from pydrake.systems.framework import Context, Diagram, DiagramBuilder
from pydrake.systems.sensors import RgbdSensor

from n2m_drake.control.arm import ArmController
from n2m_drake.control.base import BaseController
from n2m_drake.control.ik import TCP_FRAME
from n2m_drake.models import make_parser
from n2m_drake.perception.camera import CameraIntrinsics
from n2m_drake.perception.cameras import add_rgbd_sensor, free_joint
from n2m_drake.perception.cloud import DepthView, PointCloudXYZRGB
from n2m_drake.perception.point_cloud_system import PointCloudSystem, add_point_cloud_system
from n2m_drake.perception.stitch import capture_yaws, stitch
from n2m_drake.scenario import Scenario, load_scenario
from n2m_drake.scene import apply_appearance, layout_rng, randomize_directives

BASE_INSTANCE = "mobile_base"
ARM_INSTANCE = "panda"
BASE_JOINTS = ("base_x", "base_y", "base_theta")
ARM_JOINTS = tuple(f"panda_joint{i}" for i in range(1, 8))
FINGER_JOINTS = ("panda_finger_joint1", "panda_finger_joint2")
# Independent random streams derived from the scenario seed.


@dataclass
class Station:
    """A built station: the Diagram plus handles needed to drive experiments."""

    diagram: Diagram
    plant: MultibodyPlant
    scene_graph: object
    scenario: Scenario
    base_instance: ModelInstanceIndex
    arm_instance: ModelInstanceIndex
    base_controller: BaseController
    arm_controller: ArmController
    camera: RgbdSensor
    policy_camera: RgbdSensor
    point_cloud_system: PointCloudSystem
    intrinsics: CameraIntrinsics
    X_BC: RigidTransform  # depth camera in the camera body frame
    depth_range_m: tuple[float, float] = (0.1, 6.0)  # the head camera's (near, far)
    scene_offsets: dict[str, list[float]] = field(default_factory=dict)
    scene_appearance: dict[str, dict] = field(default_factory=dict)
    meshcat: Meshcat | None = None
    visualizer: MeshcatVisualizer | None = None

    # -- state helpers -----------------------------------------------------------
    # Every helper takes the root context of whatever Diagram contains the station.

    def plant_context(self, root_context: Context) -> Context:
        return self.plant.GetMyMutableContextFromRoot(root_context)

    def base_pose(self, root_context: Context) -> np.ndarray:
        """Measured base pose [x, y, θ] (θ wrapped)."""
        station_context = self.diagram.GetMyContextFromRoot(root_context)
        return self.diagram.GetOutputPort("base.pose_measured").Eval(station_context).copy()

    def set_base_pose(self, root_context: Context, pose) -> None:
        """Teleports the base to ``pose`` at rest and resets the controller reference."""
        plant_context = self.plant_context(root_context)
        self.plant.SetPositions(plant_context, self.base_instance, np.asarray(pose, float))
        self.plant.SetVelocities(plant_context, self.base_instance, np.zeros(3))
        self.base_controller.set_reference(
            self.base_controller.GetMyMutableContextFromRoot(root_context), pose
        )

    def set_free_body_pose_in_world(self, root_context: Context, body_name: str, X_WB) -> None:
        """Places a free body at world pose ``X_WB`` (at rest).

        A free body whose default pose names a ``base_frame`` (e.g. the chip box
        on ``table::top_center``) has its 6-dof joint parented to that frame, so
        Drake's SetFreeBodyPose takes the pose relative to it; this converts.
        """
        plant = self.plant
        plant_context = self.plant_context(root_context)
        body = plant.GetBodyByName(body_name)
        joint = free_joint(plant, body)
        if joint is None:
            raise ValueError(f"set_free_body_pose_in_world: {body_name} is not a free body")
        X_WJp = joint.frame_on_parent().CalcPoseInWorld(plant_context)
        X_BJc = joint.frame_on_child().GetFixedPoseInBodyFrame()
        plant.SetFreeBodyPose(plant_context, body, X_WJp.inverse() @ X_WB @ X_BJc)
        plant.SetFreeBodySpatialVelocity(plant_context, body, SpatialVelocity.Zero())

    def capture_cloud(self, root_context: Context, masked_labels=None) -> PointCloudXYZRGB:
        """Renders the head camera now (not the sampled image) and returns the world cloud,
        without the pixels of `masked_labels` (default: the robot and what it holds now,
        `masked_labels(root_context)`)."""
        if masked_labels is None:
            masked_labels = self.masked_labels(root_context)
        sensor_context = self.camera.GetMyContextFromRoot(root_context)
        return self.point_cloud_system.cloud_from_images(
            depth=self.camera.depth_image_32F_output_port().Eval(sensor_context),
            rgba=self.camera.color_image_output_port().Eval(sensor_context),
            label=self.camera.label_image_output_port().Eval(sensor_context),
            X_WB=self.camera.body_pose_in_world_output_port().Eval(sensor_context),
            masked_labels=masked_labels,
        )

    def body_poses(self, root_context: Context) -> list:
        """The plant's body poses X_W now (indexed by body index)."""
        return self.plant.get_body_poses_output_port().Eval(self.plant_context(root_context))

    def masked_labels(self, root_context: Context) -> np.ndarray:
        """The render labels the head-camera cloud drops now: the robot's own, and those of
        what the gripper holds (`perception.held`)."""
        return self.point_cloud_system.masked_labels(self.body_poses(root_context))

    def head_depth_view(self, root_context: Context) -> DepthView:
        """The head camera's depth image rendered now, with its world→camera transform (the
        robot's own body is in it)."""
        sensor_context = self.camera.GetMyContextFromRoot(root_context)
        depth = self.camera.depth_image_32F_output_port().Eval(sensor_context)
        X_WB = self.camera.body_pose_in_world_output_port().Eval(sensor_context)
        X_CW = (X_WB @ self.X_BC).inverse().GetAsMatrix4()
        return DepthView(np.array(depth.data)[..., 0], X_CW, self.intrinsics)

    def target_visibility(self, root_context: Context, p_WTarget) -> str | None:
        """Renders the head camera's depth now: None when it sees `p_WTarget`, else why not
        (`perception.cloud.target_visibility`: out of the image, out of range, or hidden by
        the scene or the robot's own body — the rule the training viewpoints pass)."""
        view = self.head_depth_view(root_context)
        return view.target_visibility(p_WTarget, self.depth_range_m)

    def capture_stitched_cloud(self, root_context: Context) -> PointCloudXYZRGB:
        """The local scene cloud S: the robot turns in place and captures N times.

        The turn is kinematic, on a scratch copy of the context (the scene is
        static meanwhile), so the caller's context is untouched. What the gripper holds at
        the start is masked in every capture of the turn: a free body does not turn with
        the kinematically set base, it stays where the hand held it (and would otherwise
        be in S, in front of the pose, unheld).
        """
        masked_labels = self.masked_labels(root_context)
        scratch = root_context.Clone()
        plant_context = self.plant.GetMyMutableContextFromRoot(scratch)
        q_base = self.plant.GetPositions(plant_context, self.base_instance)
        clouds = []
        for yaw in capture_yaws(self.scenario.perception.num_captures):
            q = q_base.copy()
            q[2] += yaw
            self.plant.SetPositions(plant_context, self.base_instance, q)
            clouds.append(self.capture_cloud(scratch, masked_labels))
        return stitch(clouds, voxel_size_m=self.scenario.perception.stitch_voxel_m)


# -----------------------------------------------------------------------------
# The builder.


def _set_pd_gains(plant: MultibodyPlant, instance, joint_names, kp, kd) -> None:
    """Gives each named joint's actuator implicit-PD gains, checking actuator order.

    The plant's desired-state port orders joints by actuator index; our
    controllers assume ``joint_names`` order, so the two must agree.
    """
    # (Pre-finalize, the per-instance overload of GetJointActuatorIndices is empty.)
    actuators = [
        plant.get_joint_actuator(i)
        for i in plant.GetJointActuatorIndices()
        if plant.get_joint_actuator(i).model_instance() == instance
    ]
    names = tuple(a.joint().name() for a in actuators)
    if names != tuple(joint_names):
        raise RuntimeError(f"actuator order {names} differs from the expected {joint_names}")
    for actuator, p, d in zip(actuators, kp, kd, strict=True):
        actuator.set_controller_gains(PdControllerGains(p=p, d=d))


def _filter_mount_collisions(plant, scene_graph, base_instance, arm_instance) -> None:
    """The arm's first links touch the base top by construction: never a collision."""
    base_bodies = [plant.get_body(i) for i in plant.GetBodyIndices(base_instance)]
    arm_root = [plant.GetBodyByName(name, arm_instance) for name in ("panda_link0", "panda_link1")]
    scene_graph.collision_filter_manager().Apply(
        CollisionFilterDeclaration().ExcludeBetween(
            plant.CollectRegisteredGeometries(base_bodies),
            plant.CollectRegisteredGeometries(arm_root),
        )
    )


def build_station(scenario: Scenario, meshcat: Meshcat | None = None) -> Station:
    """Builds the station Diagram described by ``scenario``.

    Contact: a discrete plant with SAP (required for implicit-PD actuation, and
    the solver that held a Panda grasp of a light box reliably here, design
    §10) and point contact (cheap, and stable for box-primitive geometry; TAMSI
    failed to converge at 2 ms). The robot's gravity is disabled, which stands
    for ideal gravity compensation; objects keep theirs, so a grasp holds only
    through friction.
    """
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlant(scenario.plant_config, builder)
    parser = make_parser(plant)
    robot = scenario.robot

    # Robot.
    (base_instance,) = parser.AddModels(url=robot.base_model)
    plant.RenameModelInstance(base_instance, BASE_INSTANCE)
    (arm_instance,) = parser.AddModels(url=robot.arm_model)
    plant.RenameModelInstance(arm_instance, ARM_INSTANCE)
    mount_model, _, mount_frame = robot.arm_mount_frame.partition("::")
    plant.WeldFrames(
        plant.GetFrameByName(mount_frame, plant.GetModelInstanceByName(mount_model)),
        plant.GetFrameByName("panda_link0", arm_instance),
    )

    # Scene, with seeded randomization.
    directives, offsets = randomize_directives(
        scenario.directives, scenario.randomization, layout_rng(scenario)
    )
    ProcessModelDirectives(ModelDirectives(directives=directives), parser)

    for instance in (base_instance, arm_instance):
        plant.set_gravity_enabled(instance, False)
    _set_pd_gains(plant, base_instance, BASE_JOINTS, robot.base.kp, robot.base.kd)
    arm = robot.arm
    _set_pd_gains(
        plant,
        arm_instance,
        ARM_JOINTS + FINGER_JOINTS,
        list(arm.kp) + [arm.gripper_kp] * 2,
        list(arm.kd) + [arm.gripper_kd] * 2,
    )
    plant.Finalize()
    _filter_mount_collisions(plant, scene_graph, base_instance, arm_instance)
    appearance = apply_appearance(plant, scene_graph, scenario)

    # Default (initial) configuration.
    for name, value in zip(BASE_JOINTS, robot.base.start_pose, strict=True):
        plant.GetJointByName(name, base_instance).set_default_positions([value])
    for name, value in zip(ARM_JOINTS, arm.home_q, strict=True):
        plant.GetJointByName(name, arm_instance).set_default_positions([value])
    for name in FINGER_JOINTS:
        plant.GetJointByName(name, arm_instance).set_default_positions(
            [0.5 * arm.gripper_start_width_m]
        )

    # Controllers.
    base_controller = builder.AddNamedSystem(
        "base_controller",
        BaseController(
            robot.base.start_pose,
            robot.base.max_speed_mps,
            robot.base.max_yaw_rate_radps,
            robot.base.control_period_s,
        ),
    )
    builder.Connect(
        plant.get_state_output_port(base_instance),
        base_controller.GetInputPort("state_measured"),
    )
    builder.Connect(
        base_controller.GetOutputPort("desired_state"),
        plant.get_desired_state_input_port(base_instance),
    )
    arm_controller = builder.AddNamedSystem(
        "arm_controller", ArmController(arm.home_q, arm.gripper_start_width_m)
    )
    builder.Connect(
        plant.get_state_output_port(arm_instance),
        arm_controller.GetInputPort("state_measured"),
    )
    builder.Connect(
        arm_controller.GetOutputPort("desired_state"),
        plant.get_desired_state_input_port(arm_instance),
    )

    # Head camera: RgbdSensor rendered by RenderEngineVtk.
    config = scenario.head_camera
    sampled, camera, depth_camera = add_rgbd_sensor(builder, plant, scene_graph, config)

    policy_source, policy_camera, _ = add_rgbd_sensor(
        builder, plant, scene_graph, scenario.policy_camera
    )

    cloud_system, intrinsics, X_BC = add_point_cloud_system(
        builder,
        plant,
        scene_graph,
        sampled,
        depth_camera,
        (base_instance, arm_instance),
        plant.GetFrameByName(TCP_FRAME, arm_instance),
    )

    visualizer = None
    if meshcat is not None:
        visualizer = MeshcatVisualizer.AddToBuilder(
            builder, scene_graph, meshcat, MeshcatVisualizerParams(role=Role.kIllustration)
        )

    # Exported ports.
    exports = [
        (base_controller.GetInputPort("pose_command"), "base.pose_command"),
        (arm_controller.GetInputPort("arm.position_command"), "arm.position_command"),
        (arm_controller.GetInputPort("gripper.position_command"), "gripper.position_command"),
    ]
    for port, name in exports:
        builder.ExportInput(port, name)
    for system, port_name, name in (
        (base_controller, "pose_measured", "base.pose_measured"),
        (base_controller, "velocity_measured", "base.velocity_measured"),
        (arm_controller, "arm.position_measured", "arm.position_measured"),
        (arm_controller, "arm.velocity_measured", "arm.velocity_measured"),
        (arm_controller, "gripper.position_measured", "gripper.position_measured"),
        (sampled, "color_image", f"{config.name}.rgb_image"),
        (sampled, "depth_image_32f", f"{config.name}.depth_image"),
        (sampled, "label_image", f"{config.name}.label_image"),
        (sampled, "body_pose_in_world", f"{config.name}.X_WB"),
        (cloud_system, "point_cloud", f"{config.name}.point_cloud"),
        (policy_source, "color_image", f"{scenario.policy_camera.name}.rgb_image"),
    ):
        builder.ExportOutput(system.GetOutputPort(port_name), name)
    builder.ExportOutput(plant.get_state_output_port(), "plant.state")
    builder.ExportOutput(plant.get_body_poses_output_port(), "plant.body_poses")
    builder.ExportOutput(plant.get_contact_results_output_port(), "plant.contact_results")
    builder.ExportOutput(scene_graph.get_query_output_port(), "query_object")

    diagram = builder.Build()
    diagram.set_name("station")
    station = Station(
        diagram=diagram,
        plant=plant,
        scene_graph=scene_graph,
        scenario=scenario,
        base_instance=base_instance,
        arm_instance=arm_instance,
        base_controller=base_controller,
        arm_controller=arm_controller,
        camera=camera,
        policy_camera=policy_camera,
        point_cloud_system=cloud_system,
        intrinsics=intrinsics,
        X_BC=X_BC,
        depth_range_m=(
            depth_camera.depth_range().min_depth(),
            depth_camera.depth_range().max_depth(),
        ),
        scene_offsets=offsets,
        scene_appearance=appearance,
        meshcat=meshcat,
        visualizer=visualizer,
    )
    return station


def main(argv=None) -> int:
    """``python -m n2m_drake.station --graphviz diagrams/station.svg``: render the diagram."""
    import argparse
    import subprocess

    parser = argparse.ArgumentParser(prog="python -m n2m_drake.station", description=main.__doc__)
    parser.add_argument("--scenario_file", required=True)
    parser.add_argument("--scenario_text", default=None)
    parser.add_argument("--graphviz", required=True, help="output .svg/.png (or .dot)")
    args = parser.parse_args(argv)
    station = build_station(load_scenario(filename=args.scenario_file, data=args.scenario_text))
    dot = station.diagram.GetGraphvizString(max_depth=1)
    if args.graphviz.endswith(".dot"):
        Path(args.graphviz).write_text(dot)
    else:
        fmt = Path(args.graphviz).suffix.lstrip(".")
        svg = subprocess.run(
            ["dot", f"-T{fmt}"], input=dot.encode(), capture_output=True, check=True
        )
        Path(args.graphviz).write_bytes(svg.stdout)
    print(f"wrote {args.graphviz}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
