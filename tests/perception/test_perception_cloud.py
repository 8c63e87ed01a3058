"""Back-projection, projection, world transform and the cloud container."""

import numpy as np
import pytest
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.sensors import CameraInfo

from n2m_drake.perception.camera import CameraIntrinsics
from n2m_drake.perception.cloud import (
    PointCloudXYZRGB,
    depth_rgb_to_cloud_W,
    depth_to_points_C,
    keep_mask_from_labels,
    project_points_to_pixels,
)

INTR = CameraIntrinsics()


def _plane_depth(intr: CameraIntrinsics, n_C: np.ndarray, d_m: float) -> np.ndarray:
    """z-depth of the plane n_C · p_C = d_m, ray-cast through the pixel centres."""
    u, v = np.meshgrid(np.arange(intr.width) + 0.5, np.arange(intr.height) + 0.5)
    ray = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u)], axis=-1)
    return (d_m / (ray @ n_C)).astype(np.float32)


def test_default_intrinsics_match_design_and_drake():
    assert (INTR.width, INTR.height, INTR.fx, INTR.fy, INTR.cx, INTR.cy) == (
        320,
        240,
        100.7,
        100.7,
        160.0,
        120.0,
    )
    info = CameraInfo(320, 240, 100.7, 100.7, 160.0, 120.0)
    assert CameraIntrinsics.from_drake(info) == INTR
    np.testing.assert_array_equal(INTR.K, info.intrinsic_matrix())
    assert INTR.fov_x_rad == pytest.approx(info.fov_x())
    assert np.degrees(INTR.fov_x_rad) == pytest.approx(115.6, abs=0.5)


def test_fronto_parallel_plane_back_projects_onto_plane():
    depth = np.full((240, 320), 1.7, dtype=np.float32)
    points_C, pixel_index = depth_to_points_C(depth, INTR)
    assert points_C.dtype == np.float32 and points_C.shape == (240 * 320, 3)
    np.testing.assert_array_equal(pixel_index, np.arange(240 * 320))
    np.testing.assert_allclose(points_C[:, 2], 1.7, atol=1e-6)
    # Pixel (0, 0) is back-projected through its centre (0.5, 0.5), not its corner.
    assert points_C[0, 0] == pytest.approx((0.5 - 160.0) * 1.7 / 100.7, abs=1e-6)
    assert points_C[0, 1] == pytest.approx((0.5 - 120.0) * 1.7 / 100.7, abs=1e-6)


def test_oblique_plane_back_projects_onto_plane_within_1mm():
    # A plane tilted 45° about the camera's y axis: a half-pixel error would be ~7 mm here.
    n_C = np.array([np.sqrt(0.5), 0.0, np.sqrt(0.5)])
    d_m = 1.5
    depth = _plane_depth(INTR, n_C, d_m)
    depth[depth <= 0] = np.inf
    points_C, _ = depth_to_points_C(depth, INTR)
    assert len(points_C) > 0.5 * depth.size
    residual_m = points_C.astype(np.float64) @ n_C - d_m
    assert np.abs(residual_m).max() < 1e-3


def test_pixel_round_trip_is_exact():
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.1, 8.0, size=(240, 320)).astype(np.float32)
    points_C, pixel_index = depth_to_points_C(depth, INTR)
    uv, in_image = project_points_to_pixels(points_C, INTR)
    assert in_image.all()
    np.testing.assert_array_equal(uv[:, 1] * 320 + uv[:, 0], pixel_index)


def test_projection_flags_points_behind_or_outside():
    points_C = np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 0.0], [100.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    uv, in_image = project_points_to_pixels(points_C, INTR)
    np.testing.assert_array_equal(in_image, [False, False, False, True])
    np.testing.assert_array_equal(uv[:3], -1)
    np.testing.assert_array_equal(uv[3], [160, 120])


def test_invalid_depths_are_dropped():
    depth = np.full((240, 320, 1), 2.0, dtype=np.float32)  # Drake's H×W×1 layout
    bad = {(0, 0): np.inf, (5, 7): 0.0, (100, 200): np.nan, (239, 319): -np.inf}
    for (v, u), z in bad.items():
        depth[v, u, 0] = z
    points_C, pixel_index = depth_to_points_C(depth, INTR)
    assert len(points_C) == 240 * 320 - len(bad)
    assert np.isfinite(points_C).all()
    for v, u in bad:
        assert v * 320 + u not in set(pixel_index.tolist())


def test_wrong_depth_shape_is_rejected():
    with pytest.raises(ValueError, match="depth image"):
        depth_to_points_C(np.ones((10, 10), np.float32), INTR)


def test_keep_mask_and_colours_follow_pixels():
    depth = np.full((240, 320), 1.0, dtype=np.float32)
    rgba = np.zeros((240, 320, 4), dtype=np.uint8)
    rgba[..., 0] = np.arange(320, dtype=np.uint8)[None, :]  # red encodes u mod 256
    rgba[..., 1] = np.arange(240, dtype=np.uint8)[:, None]  # green encodes v
    rgba[..., 3] = 255
    label = np.zeros((240, 320, 1), dtype=np.int16)
    label[:, :100] = 7  # "robot" pixels
    keep = keep_mask_from_labels(label, [7])
    cloud = depth_rgb_to_cloud_W(depth, rgba, INTR, np.eye(4), keep_mask=keep)
    assert len(cloud) == 240 * 220
    uv, in_image = project_points_to_pixels(cloud.xyz, INTR)
    assert in_image.all() and (uv[:, 0] >= 100).all()
    np.testing.assert_array_equal(cloud.rgb[:, 0], (uv[:, 0] % 256).astype(np.uint8))
    np.testing.assert_array_equal(cloud.rgb[:, 1], uv[:, 1].astype(np.uint8))
    np.testing.assert_array_equal(cloud.rgb[:, 2], 0)


def test_world_transform_of_a_known_camera_pose():
    # Camera at p_WC = (1, 2, 1.2) looking along world +x: C's z = W's x, C's x = W's −y,
    # C's y = W's −z.
    R_WC = RotationMatrix(np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]))
    X_WC = RigidTransform(R_WC, [1.0, 2.0, 1.2])
    depth = np.full((240, 320), np.inf, dtype=np.float32)
    depth[120, 160] = 2.0
    depth[0, 0] = 3.0
    rgb = np.zeros((240, 320, 3), np.uint8)
    cloud = depth_rgb_to_cloud_W(depth, rgb, INTR, X_WC)
    points_C, _ = depth_to_points_C(depth, INTR)
    expected = [[1.0 + p[2], 2.0 - p[0], 1.2 - p[1]] for p in points_C.astype(np.float64)]
    np.testing.assert_allclose(cloud.xyz, expected, atol=1e-6)
    # Centre pixel: (160.5 − 160) · 2 / 100.7 to the camera's right = world −y.
    np.testing.assert_allclose(cloud.xyz[1], [3.0, 2.0 - 1.0 / 100.7, 1.2 - 1.0 / 100.7], atol=1e-6)
    same = depth_rgb_to_cloud_W(depth, rgb, INTR, X_WC.GetAsMatrix4())
    np.testing.assert_array_equal(same.xyz, cloud.xyz)


def _random_cloud(n: int, seed: int = 0) -> PointCloudXYZRGB:
    rng = np.random.default_rng(seed)
    return PointCloudXYZRGB(
        rng.normal(size=(n, 3)).astype(np.float32), rng.integers(0, 256, (n, 3), dtype=np.uint8)
    )


def test_cloud_container_basics():
    a, b = _random_cloud(10, 1), _random_cloud(5, 2)
    ab = PointCloudXYZRGB.concatenate([a, b])
    assert len(ab) == 15 and len(PointCloudXYZRGB.concatenate([])) == 0
    np.testing.assert_array_equal(ab.rgb[10:], b.rgb)
    X = RigidTransform(RotationMatrix.MakeZRotation(0.3), [1.0, -2.0, 0.5])
    moved = a.transformed(X)
    np.testing.assert_allclose(
        moved.xyz, (X.GetAsMatrix4() @ np.c_[a.xyz, np.ones(10)].T).T[:, :3], atol=1e-6
    )
    np.testing.assert_allclose(moved.transformed(X.inverse()).xyz, a.xyz, atol=1e-5)
    with pytest.raises(ValueError, match="rgb"):
        PointCloudXYZRGB(np.zeros((3, 3)), np.zeros((2, 3), np.uint8))


def test_drake_point_cloud_round_trip_drops_non_finite():
    cloud = _random_cloud(50)
    pc = cloud.to_drake()
    assert pc.size() == 50 and pc.has_xyzs() and pc.has_rgbs()
    back = PointCloudXYZRGB.from_drake(pc)
    np.testing.assert_array_equal(back.xyz, cloud.xyz)
    np.testing.assert_array_equal(back.rgb, cloud.rgb)
    pc.mutable_xyzs()[:, 3] = np.nan
    assert len(PointCloudXYZRGB.from_drake(pc)) == 49


def test_npz_round_trip_is_atomic(tmp_path):
    cloud = _random_cloud(1000)
    path = tmp_path / "sub" / "scene.npz"
    cloud.to_npz(path)
    cloud.to_npz(path)  # overwrite in place
    assert sorted(p.name for p in path.parent.iterdir()) == ["scene.npz"]  # no temp files left
    back = PointCloudXYZRGB.from_npz(path)
    np.testing.assert_array_equal(back.xyz, cloud.xyz)
    np.testing.assert_array_equal(back.rgb, cloud.rgb)
    assert back.xyz.dtype == np.float32 and back.rgb.dtype == np.uint8


def test_corrupt_npz_raises_value_error_naming_the_file(tmp_path):
    good = tmp_path / "good.npz"
    _random_cloud(1000).to_npz(good)
    data = good.read_bytes()
    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(data[: len(data) // 2])
    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"not a zip file at all")
    foreign = tmp_path / "foreign.npz"
    np.savez(foreign, something=np.zeros(3))
    for bad in (truncated, garbage, foreign):
        with pytest.raises(ValueError, match=bad.name):
            PointCloudXYZRGB.from_npz(bad)
    with pytest.raises(FileNotFoundError):
        PointCloudXYZRGB.from_npz(tmp_path / "missing.npz")


def test_drake_images_and_point_cloud_system():
    from pydrake.common.value import AbstractValue
    from pydrake.systems.sensors import ImageDepth32F, ImageLabel16I, ImageRgba8U

    from n2m_drake.perception.point_cloud_system import PointCloudSystem

    depth = ImageDepth32F(320, 240)
    depth.mutable_data[:] = 2.0
    depth.mutable_data[0, 0, 0] = np.inf
    rgba = ImageRgba8U(320, 240)
    rgba.mutable_data[:] = [10, 20, 30, 255]
    label = ImageLabel16I(320, 240)
    label.mutable_data[:] = 0
    label.mutable_data[:, :10] = 5  # robot
    X_WB = RigidTransform([0.0, 0.0, 1.0])
    X_BC = RigidTransform(RotationMatrix.MakeXRotation(-np.pi / 2), [0.1, 0.0, 0.0])

    cloud = depth_rgb_to_cloud_W(depth, rgba, INTR, X_WB @ X_BC, keep_mask_from_labels(label, [5]))
    assert len(cloud) == 240 * 310
    assert np.all(cloud.rgb == [10, 20, 30])
    # Camera z (forward) = world +y after the −90° x rotation; all points 2 m in front.
    np.testing.assert_allclose(cloud.xyz[:, 1], 2.0, atol=1e-6)

    system = PointCloudSystem(INTR, X_BC, robot_labels=[5])
    context = system.CreateDefaultContext()
    for name, value in (
        ("depth_image", depth),
        ("color_image", rgba),
        ("label_image", label),
        ("camera_body_pose", X_WB),
    ):
        system.GetInputPort(name).FixValue(context, AbstractValue.Make(value))
    out = PointCloudXYZRGB.from_drake(system.GetOutputPort("point_cloud").Eval(context))
    np.testing.assert_array_equal(out.xyz, cloud.xyz)
    np.testing.assert_array_equal(out.rgb, cloud.rgb)


def test_select_takes_masks_index_arrays_lists_and_slices_alike():
    rng = np.random.default_rng(0)
    cloud = PointCloudXYZRGB(rng.random((50, 3)), rng.integers(0, 256, (50, 3), dtype=np.uint8))
    mask = cloud.xyz[:, 0] > 0.5
    index = np.flatnonzero(mask)
    for picked in (cloud.select(mask), cloud.select(index), cloud.select(list(index))):
        np.testing.assert_array_equal(picked.xyz, cloud.xyz[index])
        np.testing.assert_array_equal(picked.rgb, cloud.rgb[index])
    np.testing.assert_array_equal(cloud.select(slice(10, 20)).xyz, cloud.xyz[10:20])
    np.testing.assert_array_equal(cloud.select(np.array([-1])).xyz, cloud.xyz[-1:])
    assert len(cloud.select([])) == 0 and len(cloud.select(np.zeros(50, bool))) == 0
    with pytest.raises(IndexError):
        cloud.select(np.ones(49, bool))
    with pytest.raises(IndexError):
        cloud.select(np.array([50]))
