"""Rollout collection: the stop/resume loop (fake trials) and one real pick trial."""

import numpy as np
import pytest

from n2m_drake.cli import UserError
from n2m_drake.control.base import wrap_angle
from n2m_drake.n2m.data import collect as collect_module
from n2m_drake.n2m.data.rollouts import (
    Rollout,
    fingerprint,
    load_rollout,
    manifest_entry,
    read_manifest,
    rollout_filename,
    save_rollout,
)
from n2m_drake.policies.trials import PolicySpec
from n2m_drake.scenario import ScenarioError
from n2m_drake.scene import SceneGroup
from n2m_drake.station import build_station
from n2m_drake.tasks import make_task
from n2m_drake.tasks.regions import offset_pose, target_in_view


@pytest.fixture
def fake_trials(monkeypatch, scene_factory):
    """Trials that succeed unless index % 3 == 1, and optionally die at one index."""
    cloud, camera, target, label = scene_factory()
    calls = {"indices": [], "die_at": None}

    def fake(trial):
        if trial.index == calls["die_at"]:
            raise KeyboardInterrupt  # the run is killed while this trial is in flight
        calls["indices"].append(trial.index)
        calls.setdefault("layouts", []).append(trial.layout)
        small = cloud.select(np.arange(0, len(cloud), 50))
        rollout = Rollout(
            trial.index,
            trial.seed,
            label,
            trial.index % 3 != 1,
            small,
            camera,
            target,
            {"reason": None},
        )
        name = rollout_filename(trial.index)
        save_rollout(f"{trial.output_dir}/{name}", rollout)
        return manifest_entry(rollout, name, {"wall_time_s": 0.01})

    monkeypatch.setattr(collect_module, "run_collect_trial", fake)
    return calls


def test_stops_at_successes_and_resumes_after_a_kill(tmp_path, fake_trials):
    spec = PolicySpec("expert")
    fake_trials["die_at"] = 4
    with pytest.raises(KeyboardInterrupt):
        collect_module.collect("pick", spec, tmp_path, 5, progress=False, workers=0)
    manifest = read_manifest(tmp_path)
    assert [e["index"] for e in manifest["rollouts"]] == [0, 1, 2, 3]  # only trial 4 is lost
    fake_trials["die_at"] = None
    stats = collect_module.collect("pick", spec, tmp_path, 5, progress=False, workers=0)
    assert fake_trials["indices"] == [0, 1, 2, 3, 4, 5, 6]  # nothing done twice
    assert (stats["successes"], stats["attempts"]) == (5, 7)
    # Asking again for what is there runs nothing; other parameters are refused.
    collect_module.collect("pick", spec, tmp_path, 5, progress=False, workers=0, command="c 1")
    collect_module.collect("pick", spec, tmp_path, 5, progress=False, workers=0, command="c 1")
    assert len(fake_trials["indices"]) == 7
    assert read_manifest(tmp_path)["commands"] == ["c 1"]  # how to make it again, once
    with pytest.raises(UserError, match="use the same parameters"):
        collect_module.collect("pick", spec, tmp_path, 6, base_seed=1, progress=False, workers=0)


def test_max_attempts_bounds_a_hopeless_collection(tmp_path, fake_trials):
    stats = collect_module.collect(
        "pick", PolicySpec("expert"), tmp_path, 50, max_attempts=4, progress=False, workers=0
    )
    assert stats["attempts"] == 4 and stats["successes"] == 3


def test_real_pick_trial_records_scene_and_camera(tmp_path):
    stats = collect_module.collect(
        "pick", PolicySpec("expert"), tmp_path, 1, progress=False, workers=0
    )
    assert stats["successes"] == 1
    entry = read_manifest(tmp_path)["rollouts"][-1]
    rollout = load_rollout(tmp_path / entry["file"])
    meta = rollout.metadata
    assert rollout.success and meta["task"] == "pick" and meta["policy"] == "expert"
    # The start pose lies in the collection region (0.4 × 0.4 m, ±15°) around the reference.
    (reference,) = np.asarray(meta["X_WB_reference"])
    c, s = np.cos(reference[2]), np.sin(reference[2])
    d = rollout.X_WB[:2] - reference[:2]
    assert abs(c * d[0] + s * d[1]) <= 0.2 + 1e-9 and abs(-s * d[0] + c * d[1]) <= 0.2 + 1e-9
    assert abs(rollout.X_WB[2] - reference[2]) <= np.radians(15) + 1e-9
    # S is stitched from 3 seeded task-area poses, never the start pose (the label): each
    # within the 2 x 2 m, ±30° task area around the reference, with the box in view.
    poses = np.asarray(meta["capture_poses_W"])
    assert poses.shape == (3, 3)
    d = poses[:, :2] - reference[:2]
    assert np.all(np.abs(d @ [c, s]) <= 1.0 + 1e-9) and np.all(np.abs(d @ [-s, c]) <= 1.0 + 1e-9)
    assert np.all(np.abs(wrap_angle(poses[:, 2] - reference[2])) <= np.radians(30) + 1e-9)
    assert np.all(target_in_view(rollout.p_WTarget)(poses))
    xyz = rollout.cloud.xyz
    assert len(xyz) > 50_000
    for X_WB in poses:
        d = xyz[:, :2] - X_WB[:2]
        cp, sp = np.cos(X_WB[2]), np.sin(X_WB[2])
        forward, left = d @ [cp, sp], d @ [-sp, cp]
        assert (forward < -1.0).sum() > 1000  # the 4 captures also see behind the robot
        # No phantom robot in S: nothing above the floor over the base's footprint.
        over_base = (forward > -0.52) & (forward < 0.11) & (np.abs(left) < 0.25)
        assert over_base.sum() == 0 or xyz[over_base, 2].max() < 0.02
    # Camera model: the mast camera (~1.3 m up), 25° down, the robot's pixels masked.
    cam = rollout.camera
    assert cam.intrinsics.width == 320 and cam.intrinsics.height == 240
    assert 1.2 < cam.X_BC[2, 3] < 1.4
    assert 0.0 < cam.robot_mask.mean() < 0.5
    assert (cam.z_near_m, cam.z_far_m) == (0.1, 6.0)
    assert 0.6 < rollout.p_WTarget[2] < 1.0 and set(meta["scene_offsets"]) == {"table", "chip_box"}


def test_layouts_take_turns_per_round_of_reference_poses(tmp_path, fake_trials):
    # close_drawer's two sides each meet both layouts: (0, a) (1, a) (0, b) (1, b) ...
    assert [collect_module.trial_layout(i, ("a", "b"), 2) for i in range(6)] == list("aabbaa")
    assert collect_module.trial_layout(5, (), 2) is None
    collect_module.collect(
        "drop",
        PolicySpec("expert"),
        tmp_path,
        4,
        layouts=("drop", "pick_drop"),
        progress=False,
        workers=0,
    )
    assert fake_trials["layouts"][:4] == ["drop", "pick_drop", "drop", "pick_drop"]
    assert read_manifest(tmp_path)["collect"]["layouts"] == ["drop", "pick_drop"]
    with pytest.raises(UserError, match="use the same parameters"):  # not mixed into one set
        collect_module.collect("drop", PolicySpec("expert"), tmp_path, 5, progress=False, workers=0)


def test_a_layout_that_does_not_run_the_task_is_refused_before_any_trial(tmp_path, fake_trials):
    with pytest.raises(ScenarioError, match="not 'pick'"):
        collect_module.collect(
            "pick", PolicySpec("expert"), tmp_path, 1, layouts=("drop",), progress=False, workers=0
        )
    assert fake_trials["indices"] == []


def test_trials_cycle_through_the_reference_poses():
    from n2m_drake.n2m.data.collect import collect_start

    assert [collect_start(i, "collection", 2).reference for i in range(4)] == [0, 1, 0, 1]
    assert {collect_start(i, "collection", 1).reference for i in range(3)} == {0}
    assert collect_start(3, "task_area", 2).region == "task_area"


def test_capture_poses_do_not_depend_on_the_start_pose():
    """The label leak is gone by construction: the same scene and seed give the same capture
    poses (hence the same S) wherever the rollout starts."""
    task = make_task("pick")
    station = build_station(task.scenario(3))
    context = station.diagram.CreateDefaultContext()
    (reference,) = task.reference_poses(station, context)
    drawn = []
    for start in (reference, offset_pose(reference, 0.0, 0.3), offset_pose(reference, 0.0, -0.3)):
        station.set_base_pose(context, start)
        drawn.append(collect_module.capture_poses(station, context, task, seed=5, num=3))
    np.testing.assert_array_equal(drawn[0], drawn[1])
    np.testing.assert_array_equal(drawn[0], drawn[2])
    other = collect_module.capture_poses(station, context, task, seed=6, num=3)
    assert not np.allclose(other, drawn[0])


@pytest.fixture
def fake_scene_trials(monkeypatch, scene_factory):
    """Trials that succeed unless index % 3 == 1, recording their scene and overrides."""
    cloud, camera, target, label = scene_factory()
    seen = []

    def fake(trial):
        seen.append((trial.index, trial.scene, trial.overrides))
        rollout = Rollout(
            trial.index, trial.seed, label, trial.index % 3 != 1,
            cloud.select(np.arange(0, len(cloud), 50)), camera, target, {"reason": None},
        )  # fmt: skip
        name = rollout_filename(trial.index)
        save_rollout(f"{trial.output_dir}/{name}", rollout)
        return manifest_entry(rollout, name, {"scene": trial.scene})

    monkeypatch.setattr(collect_module, "run_collect_trial", fake)
    return seen


def test_scene_groups_fill_each_scene_in_turn_and_resume(tmp_path, fake_scene_trials):
    spec = PolicySpec("expert")
    group = SceneGroup("appearance", layout_seed=7, count=3, per_scene=2)
    stats = collect_module.collect(
        "pick", spec, tmp_path, 6, scenes=group, progress=False, workers=0
    )
    assert stats["successes"] == 6
    assert [(i, k) for i, k, _ in fake_scene_trials] == [
        (0, 0), (1, 0), (2, 0), (3, 1), (4, 1), (5, 1), (6, 2), (7, 2), (8, 2),
    ]  # fmt: skip
    assert {o for _, k, o in fake_scene_trials if k == 1} == {
        "{layout_seed: 7, appearance_seed: 1}"
    }
    manifest = read_manifest(tmp_path)
    assert manifest["collect"]["scenes"] == {
        "vary": "appearance", "layout_seed": 7, "count": 3, "per_scene": 2,
    }  # fmt: skip
    # Done: a rerun runs nothing; another grouping is refused.
    collect_module.collect("pick", spec, tmp_path, 6, scenes=group, progress=False, workers=0)
    assert len(fake_scene_trials) == 9
    with pytest.raises(UserError, match="use the same parameters"):
        other = SceneGroup("layout", count=3, per_scene=2)
        collect_module.collect("pick", spec, tmp_path, 6, scenes=other, progress=False, workers=0)


def test_a_hopeless_scene_spends_only_its_share_of_the_attempts(
    tmp_path, monkeypatch, scene_factory
):
    cloud, camera, target, label = scene_factory()

    def fake(trial):  # scene 0 never succeeds
        rollout = Rollout(
            trial.index, trial.seed, label, trial.scene != 0,
            cloud.select(np.arange(0, len(cloud), 50)), camera, target, {"reason": None},
        )  # fmt: skip
        save_rollout(f"{trial.output_dir}/{rollout_filename(trial.index)}", rollout)
        return manifest_entry(rollout, rollout_filename(trial.index), {"scene": trial.scene})

    monkeypatch.setattr(collect_module, "run_collect_trial", fake)
    group = SceneGroup("layout", count=2, per_scene=2)
    stats = collect_module.collect(
        "pick",
        PolicySpec("expert"),
        tmp_path,
        4,
        scenes=group,
        max_attempts=6,
        progress=False,
        workers=0,
    )
    scenes = [e["scene"] for e in read_manifest(tmp_path)["rollouts"]]
    assert scenes == [0, 0, 0, 1, 1]  # scene 0 spent its 3 attempts; scene 1 still got its 2
    assert stats["scenes_short"] == [0]
    with pytest.raises(UserError, match="not 2 in each of 2 scenes"):
        collect_module.collect("pick", PolicySpec("expert"), tmp_path / "x", 5, scenes=group)


def test_scene_group_overrides_and_bad_groups():
    assert SceneGroup("layout", count=2, per_scene=5).overrides(1, 123) == "{layout_seed: 1}"
    assert SceneGroup().overrides(None, 123) is None  # every trial its own layout
    # Without scenes, an appearance group gives each trial its own colours.
    assert SceneGroup("appearance", 4).overrides(None, 123) == (
        "{layout_seed: 4, appearance_seed: 123}"
    )
    for bad in (
        dict(vary="appearance"),
        dict(vary="layout", layout_seed=3),
        dict(vary="texture"),
        dict(count=2),
    ):
        with pytest.raises(UserError):
            SceneGroup(**bad)


def test_a_collections_fingerprint_tells_other_rollouts_from_new_captures():
    entry = {"index": 0, "seed": 0, "scene": 1, "X_WB": [0.1, 0.2, 0.3], "success": True,
             "num_points": 5000}  # fmt: skip
    base = fingerprint({"rollouts": [entry]})
    assert base == fingerprint({"rollouts": [dict(entry, wall_time_s=9.0)]})  # not content
    recaptured = fingerprint({"rollouts": [dict(entry, num_points=4999)]})
    assert (
        recaptured["outcomes"]
        == base["outcomes"]
        != fingerprint({"rollouts": [dict(entry, success=False)]})["outcomes"]
    )
    assert recaptured["captures"] != base["captures"] and base["rollouts"] == 1
