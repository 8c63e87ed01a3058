"""The demo start distribution is what the CLI says: the task's spread unless overridden."""

import numpy as np
import pytest

from n2m_drake.policies import trials as trials_module
from n2m_drake.policies.collect_demos import demo_trials, start_spread
from n2m_drake.policies.evaluate import make_trials
from n2m_drake.scene import trial_appearance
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


def test_random_appearance_gives_each_episode_the_colours_of_its_seed(monkeypatch):
    spread = start_spread("pick")
    plain = demo_trials("pick", range(3), base_seed=2, action_noise_m=0.0, **spread)
    varied = demo_trials(
        "pick", range(3), base_seed=2, action_noise_m=0.0, random_appearance=True, **spread
    )
    assert all(t.overrides is None for t in plain)
    assert [t.overrides for t in varied] == [trial_appearance(t.seed) for t in varied]
    assert [t.start for t in varied] == [t.start for t in plain]  # only the colours change
    scenario = make_task("pick").scenario(varied[1].seed, varied[1].overrides)
    assert scenario.appearance_seed == varied[1].seed and scenario.appearance
    evaluated = make_trials("pick", "reference", 2, seed=3, random_appearance=True)
    assert [t.overrides for t in evaluated] == [trial_appearance(3_000_000 + i) for i in (0, 1)]
    # The trial runner hands the overrides to the rollout (which builds the scene with them).
    seen = {}
    monkeypatch.setattr(trials_module, "rollout", lambda *a, **k: seen.update(k))
    trials_module.run_trial(varied[0], trials_module.PolicySpec("expert"))
    assert seen["overrides"] == varied[0].overrides
