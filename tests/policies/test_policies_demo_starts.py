"""The demo start distribution is what the CLI says: the task's spread unless overridden."""

import numpy as np
import pytest

from n2m_drake.policies.collect_demos import demo_trials, start_spread
from n2m_drake.tasks import make_task, task_names


@pytest.mark.parametrize("task", task_names())
def test_default_spread_is_the_tasks_and_realistic(task):
    spread = start_spread(task)
    depth, lateral, yaw = make_task(task).demo_spread
    assert spread == {"depth_noise_m": depth, "lateral_noise_m": lateral, "yaw_noise_deg": yaw}
    # Wider than the ±3 cm / 3° that gave a few-centimetre basin (design §4).
    assert max(depth, lateral) >= 0.08 and yaw >= 8.0


def test_overrides_replace_only_what_is_given():
    spread = start_spread("pick", lateral_noise_m=0.2)
    assert spread["lateral_noise_m"] == 0.2
    assert spread["depth_noise_m"] == make_task("pick").demo_spread[0]


def test_demo_starts_fill_the_spread_and_cycle_references():
    spread = {"depth_noise_m": 0.05, "lateral_noise_m": 0.15, "yaw_noise_deg": 10.0}
    trials = demo_trials("close_drawer", range(400), base_seed=0, action_noise_m=0.005, **spread)
    offsets = np.array([t.start.offset for t in trials])
    bounds = np.array([0.05, 0.15, np.radians(10.0)])
    assert np.all(np.abs(offsets) <= bounds + 1e-12)
    # Uniform over the box: the extremes are reached and the spread is not collapsed.
    assert np.all(np.abs(offsets).max(axis=0) > 0.95 * bounds)
    np.testing.assert_allclose(offsets.std(axis=0), bounds / np.sqrt(3), rtol=0.15)
    assert [t.start.reference for t in trials[:4]] == [0, 1, 0, 1]
    again = demo_trials("close_drawer", [7], base_seed=0, action_noise_m=0.005, **spread)
    assert again[0].start == trials[7].start and again[0].seed == trials[7].seed
