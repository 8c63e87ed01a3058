"""Occupancy grid and the per-yaw footprint checker, against brute force."""

import numpy as np
import pytest

from n2m_drake.perception.cloud import PointCloudXYZRGB
from n2m_drake.perception.occupancy import Footprint, FootprintChecker, OccupancyGrid


def _floor_and_box(seed: int = 0) -> np.ndarray:
    """A 4×4 m floor (z ≤ 3 cm, with noise), a box over x, y ∈ [0.5, 0.9] × [−0.2, 0.2]
    from 0 to 0.8 m, and a lamp above the height band."""
    rng = np.random.default_rng(seed)
    floor = np.c_[rng.uniform(-2, 2, (40_000, 2)), rng.uniform(0.0, 0.03, 40_000)]
    box = rng.uniform([0.5, -0.2, 0.0], [0.9, 0.2, 0.8], (8_000, 3))
    lamp = rng.uniform([-1.0, -1.0, 2.2], [-0.8, -0.8, 2.3], (500, 3))
    return np.concatenate([floor, box, lamp])


def test_grid_marks_box_and_ignores_floor_and_ceiling():
    xyz = _floor_and_box()
    grid = OccupancyGrid.from_cloud(PointCloudXYZRGB(xyz, np.zeros((len(xyz), 3), np.uint8)))
    assert grid.resolution_m == 0.02
    lo, hi = grid.extent_xy_m
    assert np.all(lo <= -2.0) and np.all(hi >= 2.0)  # floor extent + padding is mapped
    centres = grid.occupied_cell_centers_xy()
    # Everything occupied is the box (its cells may reach one cell beyond its faces).
    assert np.all((centres[:, 0] > 0.48) & (centres[:, 0] < 0.92))
    assert np.all(np.abs(centres[:, 1]) < 0.22)
    assert len(centres) >= 0.9 * (0.4 / 0.02) ** 2
    probe = np.array([[0.7, 0.0], [0.0, 0.0], [-0.9, -0.9], [1.5, 1.5]])
    np.testing.assert_array_equal(grid.is_occupied_xy(probe), [True, False, False, False])


def test_grid_height_band_and_unknown_semantics():
    xyz = np.array([[0.0, 0.0, 0.04], [0.1, 0.0, 0.05], [0.2, 0.0, 2.0], [0.3, 0.0, 2.01]])
    grid = OccupancyGrid.from_cloud(xyz, bounds=((-0.5, -0.5), (0.5, 0.5)))
    probe = xyz[:, :2]
    np.testing.assert_array_equal(grid.is_occupied_xy(probe), [False, True, True, False])
    far = np.array([[5.0, 5.0]])
    assert not grid.is_occupied_xy(far)[0]
    strict = OccupancyGrid.from_cloud(
        xyz, bounds=((-0.5, -0.5), (0.5, 0.5)), unknown_is_occupied=True
    )
    assert strict.is_occupied_xy(far)[0]
    # Cells are a world-anchored lattice: [k·r, (k+1)·r).
    np.testing.assert_array_equal(
        grid.cell_index([[0.0, 0.0], [0.0199, -0.0001]])[1] - grid.cell_index([[0.0, 0.0]])[0],
        [0, -1],
    )


def test_footprint_corners_w():
    fp = Footprint()
    corners = fp.corners_W(np.array([1.0, 2.0, np.pi / 2]))
    # Base x → world y, base y → world −x.
    expected = [[1.25, 1.48], [1.25, 2.11], [0.75, 2.11], [0.75, 1.48]]
    np.testing.assert_allclose(corners, expected, atol=1e-12)
    assert fp.corners_W(np.zeros((5, 3))).shape == (5, 4, 2)
    np.testing.assert_allclose(Footprint(inflation_m=0.1).corners_B()[0], [-0.62, -0.35])


def _brute_force_hits(poses, xy, x0, x1, y0, y1):
    """(N,) bool: some point of xy lies in the rectangle [x0, x1] × [y0, y1] at each pose."""
    d = xy[None, :, :] - poses[:, None, :2]
    c, s = np.cos(poses[:, 2])[:, None], np.sin(poses[:, 2])[:, None]
    qx = c * d[..., 0] + s * d[..., 1]
    qy = -s * d[..., 0] + c * d[..., 1]
    return np.any((qx >= x0) & (qx <= x1) & (qy >= y0) & (qy <= y1), axis=1)


def _cluttered_scene(seed: int):
    rng = np.random.default_rng(seed)
    floor = np.c_[rng.uniform(-2, 2, (5_000, 2)), np.zeros(5_000)]
    posts = np.c_[rng.uniform(-1.5, 1.5, (40, 2)), rng.uniform(0.1, 1.5, 40)]
    box = rng.uniform([0.3, 0.3, 0.1], [0.6, 0.5, 1.0], (2_000, 3))
    return np.concatenate([floor, posts, box])


@pytest.mark.parametrize(
    "resolution_m, num_yaw_bins, inflation_m", [(0.02, 72, 0.0), (0.05, 16, 0.05), (0.02, 360, 0.0)]
)
def test_footprint_checker_is_conservative_and_bounded(resolution_m, num_yaw_bins, inflation_m):
    xyz = _cluttered_scene(seed=int(resolution_m * 1000) + num_yaw_bins)
    grid = OccupancyGrid.from_cloud(xyz, resolution_m=resolution_m)
    fp = Footprint(inflation_m=inflation_m)
    checker = FootprintChecker(grid, fp, num_yaw_bins=num_yaw_bins)
    rng = np.random.default_rng(7)
    n = 4000
    poses = np.c_[rng.uniform(-1.8, 1.8, (n, 2)), rng.uniform(-4 * np.pi, 4 * np.pi, n)]
    free = checker.are_free(poses)

    in_band = xyz[(xyz[:, 2] >= 0.05) & (xyz[:, 2] <= 2.0), :2]
    centres = grid.occupied_cell_centers_xy()
    x0, x1, y0, y1 = fp.bounds_B(inflated=False)
    hit_centres = _brute_force_hits(poses, centres, x0, x1, y0, y1)
    hit_points = _brute_force_hits(poses, in_band, *fp.bounds_B(inflated=True))
    assert 0.1 < hit_centres.mean() < 0.9  # the scene exercises both outcomes
    # Never free when an occupied cell centre, or a raw obstacle point, is inside.
    assert not np.any(free & hit_centres)
    assert not np.any(free & hit_points)
    # Not absurdly conservative: free whenever nothing lies within the documented bound.
    b = checker.conservatism_bound_m + 1e-9
    clear_wide = ~_brute_force_hits(poses, centres, x0 - b, x1 + b, y0 - b, y1 + b)
    assert clear_wide.sum() >= 50  # the bound is wide for coarse grids and few bins
    assert np.all(free[clear_wide])

    # The scalar path agrees with the vectorized one.
    scalar = np.array([checker.is_free(*p) for p in poses[:1000]])
    np.testing.assert_array_equal(scalar, free[:1000])


def test_footprint_checker_unknown_space():
    xyz = np.array([[0.0, 0.0, 0.5]])
    bounds = ((-1.0, -1.0), (1.0, 1.0))
    lenient = FootprintChecker(OccupancyGrid.from_cloud(xyz, bounds=bounds))
    strict = FootprintChecker(
        OccupancyGrid.from_cloud(xyz, bounds=bounds, unknown_is_occupied=True)
    )
    poses = np.array([[0.2, 0.0, 0.0], [0.5, 0.5, 0.0], [0.9, 0.0, 0.0], [10.0, 10.0, 1.0]])
    # On the post; inside and clear; straddling the map edge; far outside the map.
    np.testing.assert_array_equal(lenient.are_free(poses), [False, True, True, True])
    np.testing.assert_array_equal(strict.are_free(poses), [False, True, False, False])
    for checker in (lenient, strict):
        np.testing.assert_array_equal([checker.is_free(*p) for p in poses], checker.are_free(poses))


def test_inflation_makes_the_check_stricter():
    xyz = np.array([[0.0, 0.0, 0.5]])
    grid = OccupancyGrid.from_cloud(xyz, bounds=((-2.0, -2.0), (2.0, 2.0)))
    # The post is 20 cm in front of the base's front edge (x = 0.11).
    pose = (-0.31, 0.0, 0.0)
    assert FootprintChecker(grid).is_free(*pose)
    assert not FootprintChecker(grid, Footprint(inflation_m=0.25)).is_free(*pose)


def test_clearance():
    xyz = np.array([[0.0, 0.0, 0.5]])
    grid = OccupancyGrid.from_cloud(xyz, bounds=((-2.0, -2.0), (2.0, 2.0)))
    checker = FootprintChecker(grid)
    centre_x = grid.occupied_cell_centers_xy()[0, 0]
    # Base front edge at x = pose + 0.11, cell centre at 0.01: clearance = 0.01 − (x + 0.11).
    assert checker.clearance_m(-0.5, 0.0, 0.0) == pytest.approx(centre_x + 0.5 - 0.11)
    assert checker.clearance_m(0.2, 0.0, 0.0) < 0  # the post is under the base
    assert checker.clearance_m(-1.9, 1.9, 0.0, max_distance_m=0.3) == 0.3


def _rectangle_intersects_square(poses, bounds_B, centre_xy, half_side_m):
    """(N,) bool: exact separating-axis test of the rotated rectangle vs an axis-aligned square."""
    x0, x1, y0, y1 = bounds_B
    hx, hy = (x1 - x0) / 2, (y1 - y0) / 2
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    rcx = poses[:, 0] + c * (x0 + x1) / 2 - s * (y0 + y1) / 2
    rcy = poses[:, 1] + s * (x0 + x1) / 2 + c * (y0 + y1) / 2
    ex, ey = centre_xy[0] - rcx, centre_xy[1] - rcy
    ac, as_ = np.abs(c), np.abs(s)
    return (
        (np.abs(ex) <= half_side_m + hx * ac + hy * as_)
        & (np.abs(ey) <= half_side_m + hx * as_ + hy * ac)
        & (np.abs(c * ex + s * ey) <= hx + half_side_m * (ac + as_))
        & (np.abs(-s * ex + c * ey) <= hy + half_side_m * (ac + as_))
    )


@pytest.mark.parametrize("num_yaw_bins", [72, 8])
def test_footprint_checker_covers_every_touched_cell(num_yaw_bins):
    # One occupied cell; poses whose rectangle edge passes close to it. The promise covers
    # the whole cell square (any obstacle point inside it), not only its centre.
    r = 0.02
    grid = OccupancyGrid.from_cloud(np.array([[0.013, -0.007, 0.5]]), bounds=((-1, -1), (1, 1)))
    centre = grid.occupied_cell_centers_xy()[0]
    checker = FootprintChecker(grid, num_yaw_bins=num_yaw_bins)
    rng = np.random.default_rng(11)
    n = 200_000
    theta = rng.uniform(-np.pi, np.pi, n)
    # Put the cell centre at a random point near the rectangle's boundary, in the base frame.
    x0, x1, y0, y1 = checker.footprint.bounds_B()
    qx = rng.uniform(x0 - 0.04, x1 + 0.04, n)
    qy = np.where(rng.random(n) < 0.5, y0, y1) + rng.uniform(-0.04, 0.04, n)
    swap = rng.random(n) < 0.5
    qy = np.where(swap, rng.uniform(y0 - 0.04, y1 + 0.04, n), qy)
    qx = np.where(swap, np.where(rng.random(n) < 0.5, x0, x1) + rng.uniform(-0.04, 0.04, n), qx)
    c, s = np.cos(theta), np.sin(theta)
    poses = np.c_[centre[0] - (c * qx - s * qy), centre[1] - (s * qx + c * qy), theta]
    touches = _rectangle_intersects_square(poses, checker.footprint.bounds_B(), centre, r / 2)
    free = checker.are_free(poses)
    assert 0.2 < touches.mean() < 0.8
    assert not np.any(free & touches)


def test_bounded_grid_is_the_same_area_of_the_unbounded_one():
    # float32 points (a head-camera cloud's dtype) on and near cell borders, NaNs included.
    rng = np.random.default_rng(5)
    xyz = rng.uniform([-2, -2, -0.2], [2, 2, 2.4], (20_000, 3)).astype(np.float32)
    xyz[:500, :2] = np.round(xyz[:500, :2] / 0.02) * 0.02
    xyz[500:510] = np.nan
    full = OccupancyGrid.from_cloud(xyz, bounds=((-2.5, -2.5), (2.5, 2.5)))
    for lo, hi in (((-0.31, -0.7), (0.55, 0.23)), ((-1.0, 0.02), (-0.02, 1.0))):
        part = OccupancyGrid.from_cloud(xyz, bounds=(lo, hi))
        i, j = part.origin_cell - full.origin_cell
        nx, ny = part.shape
        np.testing.assert_array_equal(part.occupied, full.occupied[i : i + nx, j : j + ny])
