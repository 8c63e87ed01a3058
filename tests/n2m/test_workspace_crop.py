"""The workspace crop (floor and far points dropped) is the same in training samples and at
inference, and a checkpoint carries it to every place that runs the network."""

import numpy as np
import pytest

from n2m_drake.n2m.data.augment import AugmentConfig, make_sample
from n2m_drake.n2m.encoders import PointNetConfig
from n2m_drake.n2m.gmm import GMMHeadConfig
from n2m_drake.n2m.inference import InferenceConfig, N2MInference
from n2m_drake.n2m.model import ModelConfig, build_model, save_checkpoint
from n2m_drake.perception.cloud import PointCloudXYZRGB
from n2m_drake.perception.filters import workspace_mask
from n2m_drake.predictors import make_predictor
from n2m_drake.predictors.config import N2M

X_WB = np.array([1.0, -0.5, 0.4])


def room(rng, n=4000):
    """A floor (z = 0), a far wall (5 m away) and a box on a table near the base."""
    floor = np.column_stack([rng.uniform(-2, 4, n), rng.uniform(-3, 2, n), np.zeros(n)])
    wall = np.column_stack([np.full(n, 6.0), rng.uniform(-3, 2, n), rng.uniform(0, 2, n)])
    box = np.column_stack([rng.uniform(1.5, 1.6, 200), rng.uniform(-0.4, -0.3, 200),
                           rng.uniform(0.75, 0.8, 200)])  # fmt: skip
    xyz = np.concatenate([floor, wall, box])
    return PointCloudXYZRGB(xyz, rng.integers(0, 255, (len(xyz), 3), dtype=np.uint8))


def test_workspace_mask_keeps_points_near_the_base_above_the_floor():
    xyz = np.array([[1.0, -0.5, 0.0], [1.5, -0.4, 0.8], [4.0, -0.5, 0.8], [1.0, 2.0, 0.5]])
    np.testing.assert_array_equal(workspace_mask(xyz, X_WB, 2.0, 0.03), [0, 1, 0, 0])
    np.testing.assert_array_equal(workspace_mask(xyz, X_WB, None, 0.03), [0, 1, 1, 1])
    np.testing.assert_array_equal(workspace_mask(xyz, X_WB, 2.0, None), [1, 1, 0, 0])
    assert workspace_mask(xyz, X_WB, None, None).all()


def test_training_samples_hold_only_the_cropped_workspace():
    rng = np.random.default_rng(0)
    cloud = room(rng)
    config = AugmentConfig(num_points=512, voxel_m=None, crop_radius_m=2.0,
                           crop_min_height_m=0.03, position_noise_m=0.0,
                           rotation_half_range_deg=0.0, translation_radius_m=0.0)  # fmt: skip
    sample = make_sample(cloud, np.arange(len(cloud)), X_WB, X_WB, config, rng)
    # T is the identity: the sample frame is the viewpoint's base frame; every point is a box's.
    xyz_W = sample.cloud[:, :3] @ np.array([[np.cos(0.4), np.sin(0.4), 0],
                                            [-np.sin(0.4), np.cos(0.4), 0], [0, 0, 1]])  # fmt: skip
    xyz_W[:, :2] += X_WB[:2]
    assert xyz_W[:, 2].min() > 0.7 and np.abs(xyz_W[:, 0] - 1.55).max() < 0.06
    off = AugmentConfig(num_points=512, voxel_m=None)
    uncropped = make_sample(cloud, np.arange(len(cloud)), X_WB, X_WB, off, rng)
    assert (uncropped.cloud[:, 2] < 0.01).mean() > 0.3  # the floor dominates without the crop
    far = np.array([5.0, 5.0, 0.0])
    with pytest.raises(ValueError, match="within the crop"):
        make_sample(cloud, np.arange(len(cloud)), far, far, config, rng)


def test_a_checkpoint_carries_its_crop_to_inference_and_the_predictor(tmp_path):
    config = ModelConfig(encoder=PointNetConfig(num_points=256, dims=(32, 64)),
                         head=GMMHeadConfig(hidden_dims=(64,)))  # fmt: skip
    model = build_model(config, seed=0)
    augment = AugmentConfig(num_points=256, crop_radius_m=2.0, crop_min_height_m=0.03)
    extra = {"task": "pick", "augment": augment.__dict__ | {"render": {}}}
    path = save_checkpoint(tmp_path / "crop.pt", model, config, extra)
    cloud = room(np.random.default_rng(1))
    inference = N2MInference.from_checkpoint(path)
    assert (inference.config.crop_radius_m, inference.config.crop_min_height_m) == (2.0, 0.03)
    points = inference.preprocess(cloud, X_WB)
    assert points[:, 2].min() > 0.7  # box points only (base frame: z is unchanged)
    # What lies outside the crop does not change the input.
    moved = PointCloudXYZRGB(cloud.xyz.copy(), cloud.rgb.copy())
    moved.xyz[:4000, 2] -= 0.01
    np.testing.assert_array_equal(inference.preprocess(moved, X_WB), points)
    predictor = make_predictor(N2M(checkpoint=str(path)), task="pick")
    assert predictor.inference.config.crop_radius_m == 2.0
    assert InferenceConfig.for_checkpoint({}).crop_radius_m is None  # older checkpoints: off
    with pytest.raises(ValueError, match="workspace crop"):
        inference.preprocess(cloud, np.array([20.0, 20.0, 0.0]))
