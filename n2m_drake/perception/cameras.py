"""Drake adapters for the RGB-D sensors: build one from a CameraConfig; the render labels of
the robot and of the free bodies it could hold."""

from __future__ import annotations

from pydrake.geometry import MakeRenderEngineVtk, RenderEngineVtkParams
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import BodyIndex, Joint, RigidBody
from pydrake.systems.sensors import RgbdSensor, RgbdSensorDiscrete


def add_rgbd_sensor(builder, plant, scene_graph, config):
    """Adds an RgbdSensor described by a CameraConfig attached to a plant frame.

    ``config.X_PB.base_frame`` names the parent frame as ``model::frame``. With
    ``fps > 0`` the images are sampled once per period (RgbdSensorDiscrete, the
    cost of a streaming camera); with ``fps == 0`` they are rendered only when
    a port is evaluated. Returns (system whose ports to use, the RgbdSensor,
    the DepthRenderCamera).
    """
    if not scene_graph.HasRenderer(config.renderer_name):
        scene_graph.AddRenderer(config.renderer_name, MakeRenderEngineVtk(renderer_params(config)))
    color_camera, depth_camera = config.MakeCameras()
    parent_model, _, parent_frame_name = (config.X_PB.base_frame or "").partition("::")
    if not parent_frame_name:
        raise ValueError(f"{config.name}.X_PB.base_frame must name a robot frame, model::frame")
    parent_frame = plant.GetFrameByName(
        parent_frame_name, plant.GetModelInstanceByName(parent_model)
    )
    sensor = RgbdSensor(
        plant.GetBodyFrameIdOrThrow(parent_frame.body().index()),
        parent_frame.GetFixedPoseInBodyFrame() @ config.X_PB.GetDeterministicValue(),
        color_camera,
        depth_camera,
    )
    if config.fps > 0:
        sensor.set_name(f"rgbd_sensor_{config.name}")
        # The discrete wrapper owns the sensor and renders once per camera period.
        source = builder.AddNamedSystem(
            config.name,
            RgbdSensorDiscrete(sensor, period=1.0 / config.fps, render_label_image=config.label),
        )
        sensor = source.sensor()
    else:
        source = builder.AddNamedSystem(config.name, sensor)
    builder.Connect(scene_graph.get_query_output_port(), source.query_object_input_port())
    return source, sensor, depth_camera


def renderer_params(camera_config) -> RenderEngineVtkParams:
    renderer = camera_config.renderer_class
    if isinstance(renderer, RenderEngineVtkParams):
        return renderer
    if renderer in ("", "RenderEngineVtk"):
        return RenderEngineVtkParams()
    raise ValueError(
        f"head_camera.renderer_class: only RenderEngineVtk is supported, got {renderer!r}"
    )


def robot_render_labels(plant, scene_graph, instances) -> list[int]:
    """Render labels of the robot's visual geometry (masked out of point clouds)."""
    labels = set()
    for instance in instances:
        for body_index in plant.GetBodyIndices(instance):
            labels |= _body_labels(plant, scene_graph, body_index)
    return sorted(labels)


FreeBodyLabels = tuple[tuple[int, tuple[int, ...]], ...]


def free_joint(plant: MultibodyPlant, body: RigidBody) -> Joint | None:
    """The joint with 6 degrees of freedom whose child is `body` (world-floating, for which the
    finalized plant has added one, or hung from a frame such as the pick table's top), or None:
    what makes a body free to be picked up and carried."""
    for index in plant.GetJointIndices(body.model_instance()):
        joint = plant.get_joint(index)
        if joint.child_body().index() == body.index() and joint.num_velocities() == 6:
            return joint
    return None


def free_body_labels(plant, scene_graph, robot_instances) -> FreeBodyLabels:
    """(body index, render labels) of every free body (`free_joint`) outside
    `robot_instances`, i.e. what the gripper could pick up and carry."""
    robot = {int(i) for i in robot_instances}
    free = []
    for index in range(plant.num_bodies()):
        body = plant.get_body(BodyIndex(index))
        if int(body.model_instance()) in robot or free_joint(plant, body) is None:
            continue
        labels = _body_labels(plant, scene_graph, body.index())
        if labels:
            free.append((int(body.index()), tuple(sorted(labels))))
    return tuple(sorted(free))


def _body_labels(plant, scene_graph, body_index) -> set[int]:
    inspector = scene_graph.model_inspector()
    labels = set()
    for geometry_id in plant.GetVisualGeometriesForBody(plant.get_body(body_index)):
        props = inspector.GetPerceptionProperties(geometry_id)
        if props is not None and props.HasProperty("label", "id"):
            labels.add(int(props.GetProperty("label", "id")))
    return labels
