"""Drake adapter: RGB-D images + camera pose → world-frame XYZRGB point cloud."""

from __future__ import annotations

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.perception import BaseField, Fields, PointCloud
from pydrake.systems.framework import LeafSystem
from pydrake.systems.sensors import ImageDepth32F, ImageLabel16I, ImageRgba8U

from n2m_drake.perception.camera import CameraIntrinsics
from n2m_drake.perception.cameras import free_body_labels, robot_render_labels
from n2m_drake.perception.cloud import PointCloudXYZRGB, depth_rgb_to_cloud_W
from n2m_drake.perception.held import HeldObjects


class PointCloudSystem(LeafSystem):
    """Back-projects the depth image into a world-frame cloud coloured by the RGB image.

    Pixels whose render label belongs to the robot are dropped, so the robot's
    own body never becomes a (phantom) obstacle in the scene cloud; with `held`, so are the
    pixels of whatever the gripper holds now (`perception.held`), judged from the
    ``body_poses`` input.

    .. pydrake_system::

        name: PointCloudSystem
        input_ports:
        - depth_image
        - color_image
        - label_image
        - camera_body_pose
        - body_poses (only with held)
        output_ports:
        - point_cloud

    ``camera_body_pose`` is X_WB of the camera body; the depth sensor sits at
    ``X_BC`` in it. The colour and depth cameras must share intrinsics and pose
    (our CameraConfig does not offset them). ``body_poses`` is the plant's port of the same
    name.
    """

    def __init__(
        self,
        intrinsics: CameraIntrinsics,
        X_BC: RigidTransform,
        robot_labels,
        held: HeldObjects | None = None,
    ):
        super().__init__()
        self._intrinsics = intrinsics
        self._X_BC = X_BC
        self._robot_labels = np.asarray(sorted(robot_labels), dtype=np.int32)
        self._held = held
        self._depth = self.DeclareAbstractInputPort(
            "depth_image", AbstractValue.Make(ImageDepth32F())
        )
        self._color = self.DeclareAbstractInputPort(
            "color_image", AbstractValue.Make(ImageRgba8U())
        )
        self._label = self.DeclareAbstractInputPort(
            "label_image", AbstractValue.Make(ImageLabel16I())
        )
        self._pose = self.DeclareAbstractInputPort(
            "camera_body_pose", AbstractValue.Make(RigidTransform())
        )
        self._body_poses = (
            self.DeclareAbstractInputPort("body_poses", AbstractValue.Make([RigidTransform()]))
            if held is not None
            else None
        )
        self.DeclareAbstractOutputPort(
            "point_cloud",
            lambda: AbstractValue.Make(PointCloud(0, Fields(BaseField.kXYZs | BaseField.kRGBs))),
            self._calc_cloud,
        )

    def masked_labels(self, body_poses=None) -> np.ndarray:
        """The render labels dropped from the cloud: the robot's, and (with `held` and
        `body_poses`) those of the objects in the hand now."""
        if self._held is None or body_poses is None:
            return self._robot_labels
        held = self._held.held_labels(body_poses)
        return np.union1d(self._robot_labels, np.asarray(held, dtype=np.int32))

    def cloud_from_images(
        self, depth, rgba, label, X_WB: RigidTransform, masked_labels=None
    ) -> PointCloudXYZRGB:
        """The plain computation behind the output port (also used for on-demand captures):
        pixels with `masked_labels` (default: the robot's) are dropped."""
        labels = np.asarray(label.data)[..., 0]
        masked = self._robot_labels if masked_labels is None else masked_labels
        keep = ~np.isin(labels, masked)
        return depth_rgb_to_cloud_W(
            np.asarray(depth.data)[..., 0],
            np.asarray(rgba.data),
            self._intrinsics,
            (X_WB @ self._X_BC).GetAsMatrix4(),
            keep_mask=keep,
        )

    def _calc_cloud(self, context, output):
        body_poses = None if self._body_poses is None else self._body_poses.Eval(context)
        cloud = self.cloud_from_images(
            self._depth.Eval(context),
            self._color.Eval(context),
            self._label.Eval(context),
            self._pose.Eval(context),
            self.masked_labels(body_poses),
        )
        output.set_value(cloud.to_drake())


def add_point_cloud_system(
    builder, plant, scene_graph, sampled, depth_camera, robot_instances, grasp_frame
) -> tuple[PointCloudSystem, CameraIntrinsics, RigidTransform]:
    """Adds the head camera's `PointCloudSystem` to `builder`, fed by the camera's `sampled`
    images and the plant's body poses: the pixels of `robot_instances` are dropped, and those
    of any free body held at `grasp_frame` (the TCP). Returns the system, the depth camera's
    intrinsics and its pose X_BC in the camera body."""
    intrinsics = CameraIntrinsics.from_drake(depth_camera.core().intrinsics())
    X_BC = depth_camera.core().sensor_pose_in_camera_body()
    held = HeldObjects(
        grasp_body=int(grasp_frame.body().index()),
        p_BG=tuple(float(v) for v in grasp_frame.GetFixedPoseInBodyFrame().translation()),
        candidates=free_body_labels(plant, scene_graph, robot_instances),
    )
    labels = robot_render_labels(plant, scene_graph, robot_instances)
    cloud_system = builder.AddNamedSystem(
        "point_cloud", PointCloudSystem(intrinsics, X_BC, labels, held)
    )
    builder.Connect(plant.get_body_poses_output_port(), cloud_system.GetInputPort("body_poses"))
    for src, dst in (
        ("depth_image_32f", "depth_image"),
        ("color_image", "color_image"),
        ("label_image", "label_image"),
        ("body_pose_in_world", "camera_body_pose"),
    ):
        builder.Connect(sampled.GetOutputPort(src), cloud_system.GetInputPort(dst))
    return cloud_system, intrinsics, X_BC
