"""Capturing the scene cloud S of an N2M rollout: where from (`capture_poses`, seeded
task-area poses, never the label) and how (`capture_scene`: turn-in-place captures, stitched,
with the camera model the augmentation re-renders through)."""

from __future__ import annotations

import numpy as np

from n2m_drake.n2m.data.render import CameraModel, planar_to_matrix4
from n2m_drake.n2m.data.rollouts import SceneCapture
from n2m_drake.perception.stitch import stitch
from n2m_drake.policies.rollout import place_robot, task_area_poses

CAPTURE_STREAM = 23


def capture_poses(station, context, task, seed: int, num: int, reference: int = 0) -> np.ndarray:
    """`num` seeded base poses to capture the scene from, drawn like navigation end poses:
    uniform in the task area (design §3: 2 × 2 m, ±30°) around reference pose `reference`,
    the target in view, the robot free of the scene (checked in the simulator's geometry).

    They depend on the scene and the seed only, never on the rollout's start pose (the label):
    a cloud captured at the label tells the network where it was taken from (point density,
    the robot's masked shadow) — measured, a 0.3 m capture shift moved the prediction 0.15 m.
    """
    rng = np.random.default_rng([seed, CAPTURE_STREAM])
    return task_area_poses(task, station, context, rng, num, reference, seed=seed)


def capture_scene(
    station, context, task, poses_W: np.ndarray | None = None, seed: int | None = None
) -> SceneCapture:
    """S and the camera model; the context is left untouched. S is stitched from the robot's
    turn-in-place captures at each of `poses_W` (None: at its current pose), with the task
    state of trial `seed` reset there (`place_robot`: the drop box stays in the hand, never
    left floating where the start pose held it); the camera model (X_BC, the robot's own
    pixels) is the current pose's, the same at any base pose."""
    if poses_W is None:
        cloud = station.capture_stitched_cloud(context)
    else:
        scratch = context.Clone()
        clouds = []
        for X_WB in poses_W:
            place_robot(task, station, scratch, X_WB, seed)
            clouds.append(station.capture_stitched_cloud(scratch))
        cloud = stitch(clouds, voxel_size_m=station.scenario.perception.stitch_voxel_m)
    sensor_context = station.camera.GetMyContextFromRoot(context)
    X_WC = station.camera.body_pose_in_world_output_port().Eval(sensor_context) @ station.X_BC
    X_WB = station.base_pose(context)
    X_BC = np.linalg.solve(planar_to_matrix4(X_WB), X_WC.GetAsMatrix4())
    labels = np.asarray(station.camera.label_image_output_port().Eval(sensor_context).data)
    # The robot's own pixels and those of what it holds: both hide the scene behind them.
    robot = station.masked_labels(context)
    config = station.scenario.head_camera
    camera = CameraModel(
        intrinsics=station.intrinsics,
        X_BC=X_BC,
        z_near_m=float(config.z_near),
        z_far_m=float(config.z_far),
        robot_mask=np.isin(labels[..., 0], robot),
    )
    perception = station.scenario.perception
    return SceneCapture(
        cloud=cloud,
        camera=camera,
        p_WTarget=np.asarray(task.target_position(station, context), dtype=np.float64),
        X_WB=X_WB,
        metadata={
            "num_captures": int(perception.num_captures),
            "stitch_voxel_m": perception.stitch_voxel_m,
            "scene_offsets": station.scene_offsets,
            "capture_poses_W": None if poses_W is None else np.asarray(poses_W).tolist(),
        },
    )
