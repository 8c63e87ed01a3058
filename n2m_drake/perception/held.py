"""What the gripper holds is part of the robot for perception: masked from head-camera clouds.

The head camera's cloud drops the robot's own pixels by render label
(`perception.cameras.robot_render_labels`). An object in the hand — the drop task's chip box,
the sequence's box after its pick — is not a robot body, so without this it stays in the
cloud: a box floating in front of the base in every real capture, and, in the stitched scene
S an N2M rollout records (captured at several task-area poses, the box in the hand at each),
one copy per capture pose, which the augmentation then re-renders at places no real view has
it. That was most of drop's train/run-time gap (measured: ~120 points at each capture pose's
(0.23, 0, 0.83) m in every drop S; masked, drop's real-vs-re-rendered prediction gap fell from
0.117 to 0.045 m).

`HeldObjects` decides, from the body poses, which free bodies are in the hand now: a free body
(one with a 6-dof joint, outside the robot) whose origin lies within `radius_m` of the grasp
point (the TCP). Objects resting anywhere else (the box on the pick table, ≥ 0.3 m from the
hand at home) are untouched, so tasks that hold nothing see exactly the clouds they saw
before.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

# The drop box's origin is 3 cm from the TCP when held (`tasks.pick.GRASP_ABOVE_CENTER_M`); an
# object this close to the grasp point is between the fingers.
HELD_RADIUS_M = 0.10


@dataclass(frozen=True)
class HeldObjects:
    """The free bodies the gripper may hold and the grasp point they are judged by.

    Attributes:
        grasp_body: body index the grasp point is fixed in (the hand).
        p_BG: the grasp point in that body's frame (3,), the TCP.
        candidates: (body index, its render labels) of every free body outside the robot.
        radius_m: a candidate whose origin is this close to the grasp point is held.
    """

    grasp_body: int
    p_BG: tuple[float, float, float]
    candidates: tuple[tuple[int, tuple[int, ...]], ...]
    radius_m: float = HELD_RADIUS_M

    def held_labels(self, body_poses: Sequence) -> list[int]:
        """Render labels of the candidates held now; `body_poses[i]` is body i's X_W (a
        RigidTransform, the plant's ``body_poses`` port)."""
        X_WH = body_poses[self.grasp_body]
        p_WG = X_WH.rotation().matrix() @ np.asarray(self.p_BG) + X_WH.translation()
        labels: list[int] = []
        for body, body_labels in self.candidates:
            if np.linalg.norm(body_poses[body].translation() - p_WG) <= self.radius_m:
                labels += body_labels
        return labels
