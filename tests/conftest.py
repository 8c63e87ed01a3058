"""Shared fixtures: synthetic scenes and rollouts for the N2M data, training and inference tests
(known geometry, no Drake)."""

import numpy as np
import pytest

from n2m_drake.n2m.data.render import CameraModel
from n2m_drake.n2m.data.rollouts import Rollout, RolloutWriter, manifest_entry, save_rollout
from n2m_drake.perception.camera import CameraIntrinsics
from n2m_drake.perception.cloud import PointCloudXYZRGB


def look_forward_X_BC(height_m: float = 1.2, pitch_deg: float = 25.0) -> np.ndarray:
    """Camera on the base's z axis at `height_m`, looking along base +x, pitched down."""
    p = np.radians(pitch_deg)
    # Columns: camera x (right) = −y_B; camera z (forward) = x_B pitched down; y = z × x.
    z_C = np.array([np.cos(p), 0.0, -np.sin(p)])
    x_C = np.array([0.0, -1.0, 0.0])
    y_C = np.cross(z_C, x_C)
    X = np.eye(4)
    X[:3, :3] = np.column_stack([x_C, y_C, z_C])
    X[:3, 3] = [0.0, 0.0, height_m]
    return X


def plane_points(origin, u_axis, v_axis, size_u, size_v, spacing):
    """Grid points of the rectangle origin + a·u + b·v, a ∈ [0, size_u], b ∈ [0, size_v]."""
    a = np.arange(0.0, size_u + 1e-9, spacing)
    b = np.arange(0.0, size_v + 1e-9, spacing)
    A, B = np.meshgrid(a, b, indexing="ij")
    return (
        np.asarray(origin)
        + A.reshape(-1, 1) * np.asarray(u_axis)
        + B.reshape(-1, 1) * np.asarray(v_axis)
    )


def make_scene(seed: int = 0, spacing: float = 0.03):
    """Floor (±3 m), a table top with a target box on it at (2, 0), colours per part."""
    rng = np.random.default_rng(seed)
    floor = plane_points((-3, -3, 0), (1, 0, 0), (0, 1, 0), 6, 6, spacing)
    table = plane_points((1.7, -0.4, 0.75), (1, 0, 0), (0, 1, 0), 0.6, 0.8, 0.02)
    box = plane_points((1.95, -0.05, 0.85), (1, 0, 0), (0, 1, 0), 0.1, 0.1, 0.01)
    legs = np.concatenate(
        [
            plane_points((x, y, 0.05), (0, 0, 1), (0.02, 0, 0), 0.7, 0.02, 0.02)
            for x in (1.72, 2.26)
            for y in (-0.38, 0.38)
        ]
    )
    xyz = np.concatenate([floor, table, legs, box]).astype(np.float32)
    rgb = np.concatenate(
        [
            np.full((len(floor), 3), 200),
            np.full((len(table), 3), (120, 80, 40)),
            np.full((len(legs), 3), (90, 60, 30)),
            np.full((len(box), 3), (220, 30, 30)),
        ]
    ).astype(np.uint8)
    xyz += rng.normal(0.0, 0.001, xyz.shape).astype(np.float32)
    camera = CameraModel(CameraIntrinsics(), look_forward_X_BC(), 0.1, 6.0, None)
    return PointCloudXYZRGB(xyz, rgb), camera, np.array([2.0, 0.0, 0.9]), np.array([1.3, 0.0, 0.0])


@pytest.fixture
def scene():
    return make_scene()


def write_rollouts(
    root,
    num: int,
    *,
    fail_every: int = 0,
    task: str = "synthetic",
    collect: dict | None = None,
    capture_offsets=None,
) -> list[Rollout]:
    """`num` synthetic rollouts (labels jittered around the scene's label) and a manifest
    (of `task`, with the `collect` parameters of `n2m.data.collect`); with `capture_offsets`
    (P, 3), the poses the scene was captured from, relative to the label, in the metadata."""
    writer = RolloutWriter(root, task, "expert", collect=collect)
    rollouts = []
    for i in range(num):
        cloud, camera, target, label = make_scene(seed=i)
        success = not (fail_every and i % fail_every == fail_every - 1)
        metadata = {
            "task": task,
            "reason": None if success else "timeout",
            "X_WB_reference": label.tolist(),
        }
        if capture_offsets is not None:
            metadata["capture_poses_W"] = (label + np.asarray(capture_offsets)).tolist()
        rollout = Rollout(
            index=i,
            seed=100 + i,
            X_WB=label + [0.02 * i, -0.01 * i, 0.01 * i],
            success=success,
            cloud=cloud,
            camera=camera,
            p_WTarget=target,
            metadata=metadata,
        )
        name = f"rollout_{i:05d}.npz"
        save_rollout(root / name, rollout)
        writer.record(manifest_entry(rollout, name))
        rollouts.append(rollout)
    return rollouts


@pytest.fixture
def scene_factory():
    return make_scene


@pytest.fixture
def rollout_factory():
    return write_rollouts


@pytest.fixture
def tiny_n2m_checkpoint(tmp_path):
    """An untrained N2M checkpoint (PointNet encoder, a few kB) for task pick."""
    from n2m_drake.n2m.encoders import PointNetConfig
    from n2m_drake.n2m.gmm import GMMHeadConfig
    from n2m_drake.n2m.model import ModelConfig, build_model, save_checkpoint

    config = ModelConfig(
        PointNetConfig(num_points=256, dims=(32, 64)), GMMHeadConfig(hidden_dims=(64,))
    )
    return save_checkpoint(tmp_path / "n2m.pt", build_model(config), config, {"task": "pick"})
