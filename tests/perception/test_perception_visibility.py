"""The head camera's target-visibility rule on hand-made depth images."""

import numpy as np
import pytest

from n2m_drake.perception.camera import CameraIntrinsics
from n2m_drake.perception.cloud import DepthView, target_visibility

K = CameraIntrinsics()  # 320×240, f = 100.7
RANGE = (0.1, 6.0)
X_CW = np.eye(4)  # camera at the world origin looking along +z


def wall(depth_m: float) -> np.ndarray:
    return np.full((K.height, K.width), depth_m, dtype=np.float32)


def test_a_point_on_the_nearest_surface_is_seen():
    assert target_visibility(wall(2.0), X_CW, K, [0.1, 0.0, 2.0], RANGE) is None
    # its own near face 8 cm in front is within the tolerance (an object's centre)
    assert target_visibility(wall(1.92), X_CW, K, [0.1, 0.0, 2.0], RANGE) is None


def test_a_nearer_surface_over_the_pixel_hides_it():
    depth = wall(np.inf)
    depth[115:125, 155:165] = 0.4  # e.g. the robot's own arm in front of the target
    assert target_visibility(depth, X_CW, K, [0.0, 0.0, 2.0], RANGE) == "occluded"
    # a pixel just beside the patch still sees it
    assert target_visibility(depth, X_CW, K, [0.3, 0.0, 2.0], RANGE) is None


def test_the_neighbourhood_is_three_by_three():
    depth = wall(np.inf)
    u, v = 160, 120  # the target's pixel below
    depth[v + 1, u + 1] = 0.5  # a diagonal neighbour hides it
    assert target_visibility(depth, X_CW, K, [0.0, 0.0, 2.0], RANGE) == "occluded"
    depth[v + 1, u + 1] = np.inf
    depth[v + 2, u] = 0.5  # two rows away does not
    assert target_visibility(depth, X_CW, K, [0.0, 0.0, 2.0], RANGE) is None


def test_too_near_to_render_counts_as_occluding():
    depth = wall(np.inf)
    depth[119:122, 159:162] = 0.0  # Drake's value for a surface nearer than the range
    assert target_visibility(depth, X_CW, K, [0.0, 0.0, 2.0], RANGE) == "occluded"


@pytest.mark.parametrize(
    "p_W, reason",
    [
        ([0.0, 0.0, -1.0], "out_of_image"),  # behind the camera
        ([5.0, 0.0, 1.0], "out_of_image"),  # far to the right of a 115° field of view
        ([0.0, 3.0, 1.0], "out_of_image"),  # below the image
        ([0.0, 0.0, 7.0], "out_of_range"),
        ([0.0, 0.0, 0.05], "out_of_range"),
    ],
)
def test_points_outside_the_frustum_are_not_seen(p_W, reason):
    assert target_visibility(wall(np.inf), X_CW, K, p_W, RANGE) == reason


def test_the_camera_pose_is_applied():
    X_CW_moved = np.eye(4)
    X_CW_moved[0, 3] = -1.0  # the camera 1 m to the world's +x: the point lands at its centre
    depth = wall(np.inf)
    depth[115:125, 155:165] = 0.4
    assert target_visibility(depth, X_CW_moved, K, [1.0, 0.0, 2.0], RANGE) == "occluded"
    assert target_visibility(depth, X_CW, K, [1.0, 0.0, 2.0], RANGE) is None


def test_depth_view_applies_the_rule_and_finds_what_it_looked_past():
    depth = wall(2.0)
    depth[115:125, 155:165] = 0.4
    view = DepthView(depth, X_CW, K)
    assert view.target_visibility([0.0, 0.0, 2.0], RANGE) == "occluded"
    assert view.target_visibility([0.3, 0.0, 2.0], RANGE) is None
    points = np.array(
        [
            [0.3, 0.0, 1.0],  # in front of the wall: the view looked past it (not there then)
            [0.3, 0.0, 2.0],  # on the wall: seen, not past
            [0.0, 0.0, 1.0],  # behind the near patch: hidden, not past
            [0.0, 0.0, -1.0],  # behind the camera: outside the view
        ]
    )
    np.testing.assert_array_equal(view.seen_through(points, 0.05), [True, False, False, False])
