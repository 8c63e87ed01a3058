"""The held-object rule on hand-made body poses: a free body near the grasp point is held."""

import numpy as np
from pydrake.math import RigidTransform, RollPitchYaw

from n2m_drake.perception.held import HeldObjects


def _held(radius_m=0.10):
    # Body 1 is the hand, its grasp point 0.1 m along its z; bodies 2 and 3 are free objects.
    return HeldObjects(
        grasp_body=1, p_BG=(0.0, 0.0, 0.1), candidates=((2, (7,)), (3, (8, 9))), radius_m=radius_m
    )


def test_a_body_at_the_grasp_point_is_held_and_one_away_from_it_is_not():
    X_WH = RigidTransform(RollPitchYaw(np.pi, 0.0, 0.3), [1.0, 2.0, 0.9])  # hand pointing down
    p_WG = X_WH @ np.array([0.0, 0.0, 0.1])
    np.testing.assert_allclose(p_WG, [1.0, 2.0, 0.8], atol=1e-12)
    poses = [RigidTransform(), X_WH, RigidTransform(p_WG + [0.0, 0.0, -0.03]),
             RigidTransform([1.5, 2.0, 0.75])]  # fmt: skip
    assert _held().held_labels(poses) == [7]
    # Both within a generous radius; none once the box is put down away from the hand.
    assert sorted(_held(radius_m=1.0).held_labels(poses)) == [7, 8, 9]
    poses[2] = RigidTransform([0.0, 0.0, 0.75])
    assert _held().held_labels(poses) == []
