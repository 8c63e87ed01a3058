"""Voxel downsampling, outlier removal, cropping and stitching."""

import numpy as np
import open3d as o3d
import pytest

from n2m_drake.perception.cloud import PointCloudXYZRGB
from n2m_drake.perception.filters import (
    VoxelGrid,
    crop_box,
    grid_inlier_mask,
    remove_statistical_outliers,
    statistical_inlier_index,
    voxel_downsample,
    voxel_keys,
)
from n2m_drake.perception.stitch import capture_base_poses, capture_yaws, stitch


def _two_coloured_blobs(n_per_blob: int = 10_000, seed: int = 0) -> PointCloudXYZRGB:
    rng = np.random.default_rng(seed)
    red = rng.uniform(0.0, 0.1, size=(n_per_blob, 3))
    blue = rng.uniform(0.0, 0.1, size=(n_per_blob, 3)) + [1.0, 0.0, 0.0]
    rgb = np.zeros((2 * n_per_blob, 3), np.uint8)
    rgb[:n_per_blob] = [255, 0, 0]
    rgb[n_per_blob:] = [0, 0, 255]
    return PointCloudXYZRGB(np.concatenate([red, blue]), rgb)


def test_voxel_downsample_reduces_a_dense_cloud_and_keeps_colours():
    cloud = _two_coloured_blobs()
    down = voxel_downsample(cloud, 0.01)
    # Each 10 cm blob spans at most 11³ voxels of 1 cm (it may straddle voxel boundaries).
    assert 1000 <= len(down) <= 2 * 11**3
    is_red = down.xyz[:, 0] < 0.5
    assert np.all(down.rgb[is_red] == [255, 0, 0])
    assert np.all(down.rgb[~is_red] == [0, 0, 255])
    # One point per voxel, and each output point lies in the voxel it stands for.
    keys = np.floor(down.xyz / 0.01).astype(np.int64)
    assert len(np.unique(keys, axis=0)) == len(down)


def test_voxel_downsample_averages_colours_and_positions():
    xyz = np.array([[0.001, 0.001, 0.001], [0.009, 0.009, 0.009], [0.5, 0.5, 0.5]])
    rgb = np.array([[0, 100, 200], [10, 200, 255], [1, 2, 3]], np.uint8)
    down = voxel_downsample(PointCloudXYZRGB(xyz, rgb), 0.01)
    assert len(down) == 2
    np.testing.assert_allclose(down.xyz[0], [0.005] * 3, atol=1e-7)
    np.testing.assert_array_equal(down.rgb[0], [5, 150, 228])  # 227.5 rounds to even
    np.testing.assert_array_equal(down.rgb[1], [1, 2, 3])


def test_voxel_downsample_is_order_independent_and_deterministic():
    cloud = _two_coloured_blobs(2000)
    perm = np.random.default_rng(1).permutation(len(cloud))
    a = voxel_downsample(cloud, 0.02)
    b = voxel_downsample(cloud.select(perm), 0.02)
    np.testing.assert_allclose(a.xyz, b.xyz, atol=1e-6)
    np.testing.assert_array_equal(a.rgb, b.rgb)
    np.testing.assert_array_equal(voxel_downsample(cloud, 0.02).xyz, a.xyz)


def test_voxel_grid_means_of_a_subset_equal_the_full_downsample():
    cloud = _two_coloured_blobs(3000)
    grid = VoxelGrid(cloud, 0.02)
    full = voxel_downsample(cloud, 0.02)
    assert grid.num_voxels == len(full)
    rng = np.random.default_rng(2)
    for some in (rng.integers(0, grid.num_voxels, 50), rng.permutation(grid.num_voxels)[:50]):
        subset = grid.means(some)  # with repeats, then without
        np.testing.assert_allclose(subset.xyz, full.xyz[some], atol=1e-7)
        np.testing.assert_array_equal(subset.rgb, full.rgb[some])
    # As many draws as points or more: the every-voxel lookup, bit-identical to the runs.
    many = rng.integers(0, grid.num_voxels, len(cloud))
    looked_up = grid.means(many)
    gathered = [VoxelGrid(cloud, 0.02).means(many[i : i + 50]) for i in range(0, 500, 50)]
    np.testing.assert_array_equal(looked_up.xyz[:500], np.concatenate([g.xyz for g in gathered]))
    np.testing.assert_array_equal(looked_up.rgb[:500], np.concatenate([g.rgb for g in gathered]))
    np.testing.assert_allclose(looked_up.xyz, full.xyz[many], atol=1e-7)
    with pytest.raises(ValueError, match="empty"):
        VoxelGrid(PointCloudXYZRGB.empty(), 0.02)


def test_voxel_downsample_matches_open3d_when_lattices_coincide():
    voxel = 0.05
    rng = np.random.default_rng(2)
    xyz = rng.uniform(voxel, 1.0, size=(5000, 3))
    xyz[0] = voxel / 2  # Open3D anchors at min_bound − voxel/2 = 0, like our lattice
    rgb = rng.integers(0, 256, (5000, 3), dtype=np.uint8)
    ours = voxel_downsample(PointCloudXYZRGB(xyz, rgb), voxel)
    pcd = o3d.geometry.PointCloud()
    pcd.points = o3d.utility.Vector3dVector(xyz.astype(np.float32).astype(np.float64))
    pcd.colors = o3d.utility.Vector3dVector(rgb / 255.0)
    ref = pcd.voxel_down_sample(voxel)
    ref_xyz = np.asarray(ref.points)
    order = np.lexsort(ref_xyz.T[::-1])
    mine = np.lexsort(ours.xyz.T[::-1].astype(np.float64))
    assert len(ours) == len(ref_xyz)
    np.testing.assert_allclose(ours.xyz[mine], ref_xyz[order], atol=1e-6)
    ref_rgb = np.asarray(ref.colors)[order] * 255.0
    assert np.abs(ours.rgb[mine].astype(float) - ref_rgb).max() <= 0.5 + 1e-6


def test_voxel_downsample_rejects_bad_size_and_handles_empty():
    with pytest.raises(ValueError, match="voxel_size_m"):
        voxel_downsample(_two_coloured_blobs(10), 0.0)
    assert len(voxel_downsample(PointCloudXYZRGB.empty(), 0.01)) == 0


def test_statistical_outlier_removal_drops_an_isolated_far_point():
    rng = np.random.default_rng(3)
    plane = np.c_[rng.uniform(0, 1, (3000, 2)), np.zeros(3000)]
    xyz = np.concatenate([plane, [[0.5, 0.5, 3.0]]])
    rgb = np.zeros((len(xyz), 3), np.uint8)
    rgb[-1] = [9, 9, 9]
    cloud = PointCloudXYZRGB(xyz, rgb)
    kept = remove_statistical_outliers(cloud, nb_neighbors=20, std_ratio=2.0)
    assert not np.any(kept.xyz[:, 2] > 1.0)
    assert len(kept) >= 0.95 * 3000  # the plane itself survives
    assert not np.any(np.all(kept.rgb == 9, axis=1))
    index = statistical_inlier_index(cloud)
    assert np.all(np.diff(index) > 0) and len(cloud) - 1 not in index
    np.testing.assert_array_equal(statistical_inlier_index(cloud), index)  # deterministic


def test_statistical_outlier_removal_keeps_tiny_clouds():
    tiny = _two_coloured_blobs(5)
    assert len(remove_statistical_outliers(tiny, nb_neighbors=20)) == len(tiny)


def test_crop_box_is_inclusive():
    xyz = np.array([[0, 0, 0], [1, 1, 1], [2, 2, 2], [0.5, -0.1, 0.5]], np.float32)
    cloud = PointCloudXYZRGB(xyz, np.arange(12, dtype=np.uint8).reshape(4, 3))
    cropped = crop_box(cloud, (0, 0, 0), (1, 1, 1))
    np.testing.assert_array_equal(cropped.xyz, xyz[:2])
    np.testing.assert_array_equal(cropped.rgb, cloud.rgb[:2])
    assert len(crop_box(cloud, (-np.inf,) * 3, (np.inf,) * 3)) == 4
    with pytest.raises(ValueError):
        crop_box(cloud, (1, 0, 0), (0, 1, 1))


def test_capture_yaws_and_poses():
    np.testing.assert_allclose(np.degrees(capture_yaws()), [0, 90, 180, 270])
    poses = capture_base_poses((1.0, 2.0, 3.0), n=4)
    np.testing.assert_allclose(poses[:, :2], [[1.0, 2.0]] * 4)
    assert np.all((poses[:, 2] > -np.pi) & (poses[:, 2] <= np.pi))
    d = np.angle(np.exp(1j * (poses[:, 2] - 3.0)))
    np.testing.assert_allclose(np.mod(d, 2 * np.pi), capture_yaws(), atol=1e-12)


def test_stitch_overlapping_captures_does_not_double_density():
    rng = np.random.default_rng(4)
    wall = np.c_[np.full(20_000, 2.0), rng.uniform(-1, 1, (20_000, 2))]
    a = PointCloudXYZRGB(wall[:12_000], np.full((12_000, 3), 50, np.uint8))
    b = PointCloudXYZRGB(wall[8_000:], np.full((12_000, 3), 50, np.uint8))
    alone = stitch([PointCloudXYZRGB(wall, np.full((20_000, 3), 50, np.uint8))], 0.02)
    merged = stitch([a, b], voxel_size_m=0.02)
    assert len(merged) == len(alone)
    assert len(stitch([a, b], voxel_size_m=None)) == 24_000


def _brute_force_block_neighbours(xyz: np.ndarray, cell_m: float) -> np.ndarray:
    cells = np.floor(xyz / cell_m).astype(np.int64)
    near = np.abs(cells[:, None, :] - cells[None, :, :]).max(axis=2) <= 1
    return near.sum(axis=1) - 1


@pytest.mark.parametrize("max_dense_cells", [4_000_000, 0])  # dense grid, sorted keys
def test_grid_inlier_mask_counts_the_neighbour_block(max_dense_cells):
    rng = np.random.default_rng(3)
    dense = rng.uniform(-0.3, 0.3, (400, 3))
    lone = np.array([[2.0, 2.0, 2.0], [2.05, 2.0, 2.0], [-3.0, 1.0, 0.5]])
    xyz = np.concatenate([dense, lone, rng.uniform(-1.5, 1.5, (200, 3))])
    expected = _brute_force_block_neighbours(xyz, 0.08)
    for m in (1, 2, 5):
        mask = grid_inlier_mask(xyz, 0.08, m, max_dense_cells=max_dense_cells)
        np.testing.assert_array_equal(mask, expected >= m)
    mask = grid_inlier_mask(xyz, 0.08, 1, max_dense_cells=max_dense_cells)
    assert mask[:400].all() and list(mask[400:403]) == [True, True, False]
    # A point exactly one cell away per axis counts; two cells away does not.
    pair = np.array([[0.01, 0.01, 0.01], [0.17, 0.01, 0.01], [0.09, 0.09, 0.09]])
    np.testing.assert_array_equal(
        grid_inlier_mask(pair, 0.08, 1, max_dense_cells), [True, True, True]
    )
    np.testing.assert_array_equal(
        grid_inlier_mask(pair[:2], 0.08, 1, max_dense_cells), [False, False]
    )


def test_grid_inlier_mask_rejects_bad_settings():
    assert grid_inlier_mask(np.zeros((0, 3)), 0.1, 1).shape == (0,)
    with pytest.raises(ValueError, match="cell_m"):
        grid_inlier_mask(np.zeros((2, 3)), 0.0, 1)
    with pytest.raises(ValueError, match="min_neighbors"):
        grid_inlier_mask(np.zeros((2, 3)), 0.1, 0)


def test_voxel_keys_are_world_anchored_and_bounded():
    a = voxel_keys(np.array([[0.011, -0.009, 5.005]]), 0.01)
    b = voxel_keys(np.array([[0.019, -0.001, 5.009], [0.0, 0.0, 0.0]]), 0.01)
    assert a[0] == b[0] and b[1] != a[0]
    with pytest.raises(ValueError, match="beyond"):
        voxel_keys(np.array([[1e5, 0.0, 0.0]]), 0.01)
