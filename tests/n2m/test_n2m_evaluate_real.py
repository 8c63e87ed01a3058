"""n2m.evaluate judges what runs: the real head-camera capture at navigation poses in the
rollout's own scene, not a view re-rendered from the stitched cloud."""

import json
import shutil

import numpy as np
import pytest

from n2m_drake.cli import UserError
from n2m_drake.n2m import evaluate as evaluate_module
from n2m_drake.n2m import pose_metrics
from n2m_drake.n2m.data.capture import capture_poses, capture_scene
from n2m_drake.n2m.data.rollouts import (
    Rollout,
    RolloutWriter,
    manifest_entry,
    rollout_filename,
    save_rollout,
)
from n2m_drake.n2m.inference import N2MInference
from n2m_drake.policies.rollout import build_rollout, place_robot
from n2m_drake.tasks import make_task

SEEDS = (11, 12)


@pytest.fixture(scope="module")
def pick_rollouts(tmp_path_factory):
    """Two 'successful' pick rollouts in real scenes (label: the reference pose; no policy
    run, the evaluation only needs the scene, S and the label)."""
    task = make_task("pick")
    writer = RolloutWriter(tmp_path_factory.mktemp("real") / "data", "pick", "expert")
    for index, seed in enumerate(SEEDS):
        station, _, diagram = build_rollout(task, task.make_expert(None), seed)
        context = diagram.CreateDefaultContext()
        references = task.reference_poses(station, context)
        place_robot(task, station, context, references[0], seed)
        scene = capture_scene(
            station, context, task, capture_poses(station, context, task, seed, 2)
        )
        record = Rollout(
            index=index,
            seed=seed,
            X_WB=references[0],
            success=True,
            cloud=scene.cloud,
            camera=scene.camera,
            p_WTarget=scene.p_WTarget,
            metadata={**scene.metadata, "X_WB_reference": references.tolist()},
        )
        save_rollout(writer.root / rollout_filename(index), record)
        writer.record(manifest_entry(record, rollout_filename(index), {}))
    return writer.root


def test_evaluation_feeds_the_real_capture_at_each_navigation_pose(
    pick_rollouts, tiny_n2m_checkpoint, monkeypatch
):
    seen = []
    original = N2MInference.predict

    def spy(self, cloud, X_WB):
        seen.append((cloud, np.asarray(X_WB).copy()))
        return original(self, cloud, X_WB)

    monkeypatch.setattr(N2MInference, "predict", spy)
    result = evaluate_module.evaluate(tiny_n2m_checkpoint, pick_rollouts, "all", views=2)
    rows = result["predictions"]
    assert len(rows) == 2 * len(SEEDS)
    # Independently: rebuild each scene and capture the head camera at the row's pose.
    task = make_task("pick")
    for row in rows:
        seed = SEEDS[row["rollout"]]
        station, _, diagram = build_rollout(task, task.make_expert(None), seed)
        context = diagram.CreateDefaultContext()
        nav = np.asarray(row["navigation_pose"])
        place_robot(task, station, context, nav, seed)
        real = station.capture_cloud(context)
        fed = [c for c, X in seen if np.array_equal(X, nav)]
        assert fed, "no prediction was made from this navigation pose"
        # The first input at the pose is exactly the real capture (the re-rendered view of S
        # at the same pose is a different cloud, fed second, for the rendered_* columns).
        np.testing.assert_array_equal(fed[0].xyz, real.xyz)
        assert len(fed) >= 2 and not (
            len(fed[1]) == len(real) and np.array_equal(fed[1].xyz, real.xyz)
        )
    summary = result["summary"]
    assert summary["input"].startswith("real head-camera captures")
    for key in ("nll_mean", "rendered_nll_mean", "render_gap_m_median"):
        assert np.isfinite(summary[key])
    assert summary["capture_shift_pairs"] >= 1
    assert summary["capture_shift_prediction_m_median"] >= 0.0
    assert np.isfinite(summary["capture_shift_along_offset_m_mean"])
    assert len(summary["capture_shift_same_mode"]) == summary["capture_shift_pairs"]
    assert summary["capture_shift_mode_switch_fraction"] == 0.0  # pick has one mode
    assert summary["mode_sigma_m_median"] > 0 and summary["capture_shift_in_sigmas_median"] >= 0


def test_simulator_views_are_the_head_camera_at_the_kept_viewpoints(pick_rollouts, monkeypatch):
    from n2m_drake.n2m.data import sim_views
    from n2m_drake.n2m.data.augment import AugmentConfig
    from n2m_drake.n2m.data.dataset import N2MDataset
    from n2m_drake.perception.filters import voxel_downsample

    config = AugmentConfig(num_viewpoints=8, view_source="simulator")
    cache = pick_rollouts.parent / "cache"
    dataset = N2MDataset(pick_rollouts, split="all", config=config, cache_dir=cache)
    assert len(dataset) > 0
    r, k = 0, 0
    pose = dataset.views[r].poses_WB[k]
    task = make_task("pick")
    station, _, diagram = build_rollout(task, task.make_expert(None), SEEDS[r])
    context = diagram.CreateDefaultContext()
    place_robot(task, station, context, pose, SEEDS[r])
    expected = voxel_downsample(station.capture_cloud(context), config.voxel_m)
    view = dataset.view_cloud(r, k)
    np.testing.assert_allclose(view.xyz, expected.xyz, atol=1e-6)
    np.testing.assert_array_equal(view.rgb, expected.rgb)
    item = dataset[(0, 0)]
    assert item["cloud"].shape == (8192, 6) and np.isfinite(item["cloud"].numpy()).all()
    # A second dataset reads the cache: nothing is captured again.
    monkeypatch.setattr(sim_views, "capture_views", lambda *a, **k: pytest.fail("recaptured"))
    again = N2MDataset(  # in this process, where the patch would catch a capture
        pick_rollouts, split="all", config=config, cache_dir=cache, capture_workers=0
    )
    np.testing.assert_array_equal(again.view_cloud(r, k).xyz, view.xyz)


def test_simulator_views_captured_in_parallel_are_the_serial_ones(
    pick_rollouts, tmp_path, monkeypatch
):
    from n2m_drake.n2m.data import sim_views
    from n2m_drake.n2m.data.augment import AugmentConfig
    from n2m_drake.n2m.data.dataset import N2MDataset

    config = AugmentConfig(num_viewpoints=4, view_source="simulator")
    serial, parallel = (
        N2MDataset(
            pick_rollouts, split="all", config=config, cache_dir=tmp_path / name,
            capture_workers=workers,
        )
        for name, workers in (("serial", 0), ("parallel", 2))
    )  # fmt: skip
    assert len(serial.rollouts) >= 2 and len(parallel) == len(serial)
    for r, views in enumerate(serial.views):
        for k in range(len(views.poses_WB)):
            a, b = parallel.view_cloud(r, k), serial.view_cloud(r, k)
            np.testing.assert_array_equal(a.xyz, b.xyz)
            np.testing.assert_array_equal(a.rgb, b.rgb)
    # With 4 candidates some rollout keeps no viewpoint: its (empty) entry is read, too.
    assert min(len(v.poses_WB) for v in serial.views) == 0
    monkeypatch.setattr(sim_views, "capture_views", lambda *a, **k: pytest.fail("recaptured"))
    N2MDataset(
        pick_rollouts, split="all", config=config, cache_dir=tmp_path / "serial",
        capture_workers=0,
    )  # fmt: skip


def test_capture_shift_check_catches_a_model_that_reads_the_capture_pose(pick_rollouts, tmp_path):
    """A 'leaky' model that always answers "stand where the cloud was taken" (its mixture at
    the base frame's origin) moves with the capture: the check must report the full 0.3 m."""
    import torch

    from n2m_drake.n2m.encoders import PointNetConfig
    from n2m_drake.n2m.gmm import GMMHeadConfig
    from n2m_drake.n2m.model import ModelConfig, build_model, save_checkpoint

    config = ModelConfig(
        PointNetConfig(num_points=256, dims=(32, 64)),
        GMMHeadConfig(hidden_dims=(64,), init_std=(0.05, 0.05, 0.05)),
    )
    model = build_model(config, seed=0)
    with torch.no_grad():
        for p in model.head.parameters():
            p.zero_()  # the output no longer depends on the cloud
    model.head.initialize_from_poses(np.zeros((4, 3)))
    path = save_checkpoint(tmp_path / "leaky.pt", model, config, {"task": "pick"})
    summary = evaluate_module.evaluate(path, pick_rollouts, "all", views=1)["summary"]
    assert summary["capture_shift_pairs"] >= 1
    assert summary["capture_shift_prediction_m_median"] == pytest.approx(0.3, abs=0.02)
    lo, hi = summary["capture_shift_prediction_m_median_ci95"]
    assert lo <= summary["capture_shift_prediction_m_median"] <= hi
    assert len(summary["capture_shift_prediction_m"]) == summary["capture_shift_pairs"]
    assert np.mean(summary["capture_shift_along_offset_m"]) == pytest.approx(
        summary["capture_shift_along_offset_m_mean"]
    )
    assert len(summary["capture_shift_sigma_m"]) == summary["capture_shift_pairs"]
    # It moves *with* the capture (the signed part along the offset is the whole move), and by
    # 0.3 / 0.05 = 6 of its own σ (its mixture: σ 5 cm).
    assert summary["capture_shift_along_offset_m_mean"] == pytest.approx(0.3, abs=0.02)
    assert summary["mode_sigma_m_median"] == pytest.approx(0.05, rel=0.05)
    assert summary["capture_shift_in_sigmas_median"] == pytest.approx(6.0, rel=0.1)
    assert summary["capture_shift_mahalanobis_median"] == pytest.approx(6.0, rel=0.1)
    # The views re-rendered from S at the same poses move it just as far (the leak is the
    # model's, not the real camera's), pair for pair.
    assert summary["rendered_capture_shift_prediction_m_median"] == pytest.approx(0.3, abs=0.02)
    assert len(summary["rendered_capture_shift_prediction_m"]) == summary["capture_shift_pairs"]


def test_moves_are_measured_against_the_modes_world_frame_shape():
    """A ridge-shaped mode (σ 0.2 m along B's x, 0.02 m across), seen from a base facing +y:
    in the world the ridge runs along y. A 0.2 m move along it is one σ; 0.02 m across it
    is one σ too, and only the latter counts as across."""
    from types import SimpleNamespace

    result = SimpleNamespace(
        X_WB=np.array([1.0, 2.0, 0.0]),
        means_W=np.array([[1.0, 2.0, 0.0], [5.0, 5.0, 0.0]]),
        covariances=np.array([np.diag([0.2**2, 0.02**2, 0.01]), np.eye(3)]),
    )
    X_WB = np.array([0.0, 0.0, np.pi / 2])  # the cloud's base frame: x_B = +y_W
    covariance_W = pose_metrics.mode_covariance_W(result, X_WB)
    np.testing.assert_allclose(covariance_W, np.diag([0.02**2, 0.2**2]), atol=1e-12)
    spread = pose_metrics.spread(covariance_W)
    assert spread["mode_sigma_minor_m"] == pytest.approx(0.02)
    assert spread["mode_sigma_major_m"] == pytest.approx(0.2)
    assert spread["mode_sigma_m"] == pytest.approx(np.sqrt((0.2**2 + 0.02**2) / 2))
    along = pose_metrics.move_in_spread(np.array([0.0, 0.2]), covariance_W)
    across = pose_metrics.move_in_spread(np.array([0.02, 0.0]), covariance_W)
    assert along == pytest.approx((1.0, 0.0), abs=1e-9)
    assert across == pytest.approx((1.0, 0.02), abs=1e-9)


def test_median_ci95_brackets_the_median_and_is_seeded():
    median_ci95 = pose_metrics.median_ci95
    rng = np.random.default_rng(3)
    values = rng.exponential(0.03, 29)
    lo, hi = median_ci95(values)
    assert lo < float(np.median(values)) < hi and hi - lo < 0.05
    assert median_ci95(values) == [lo, hi]  # the same seed, the same interval
    assert median_ci95([]) is None
    assert median_ci95([0.02] * 5) == [0.02, 0.02]
    # Resampling whole groups: pairs that share a scene are not independent, so the interval
    # of 29 values in 3 tight groups is wider than if they were 29 draws.
    groups = np.repeat([0, 1, 2], [10, 10, 9])
    clustered = np.array([0.01, 0.03, 0.06])[groups] + rng.normal(0, 1e-3, 29)
    lo_g, hi_g = median_ci95(clustered, groups)
    lo_i, hi_i = median_ci95(clustered)
    assert lo_g <= float(np.median(clustered)) <= hi_g
    assert hi_g - lo_g > 2 * (hi_i - lo_i)
    assert median_ci95(clustered, groups) == [lo_g, hi_g]


def test_cli_passes_the_frame_averaging_settings(tmp_path, monkeypatch):
    seen = {}

    def fake_evaluate(checkpoint, data, *args):
        seen["args"] = args
        return {"summary": {}, "predictions": []}

    monkeypatch.setattr(evaluate_module, "evaluate", fake_evaluate)
    output = tmp_path / "eval.json"
    argv = ["--checkpoint", "c.pt", "--data", "d", "--num_frames", "5", "--frame_radius_m", "0.2"]
    assert evaluate_module.main([*argv, "--frame_yaw_deg", "10", "--output", str(output)]) == 0
    # rollouts, views, seed, num_draws, num_frames, frame_radius_m, frame_yaw_deg, ensemble,
    # draw_order
    assert seen["args"] == ("val", 10, 0, 1, 5, 0.2, 10.0, [], "random")
    assert "--num_frames 5" in output.read_text()
    hashed = [*argv, "--draw_order", "world_hash", "--output", str(tmp_path / "h.json")]
    assert evaluate_module.main(hashed) == 0 and seen["args"][-1] == "world_hash"


def test_unseen_rollouts_are_those_the_run_neither_trained_nor_validated_on(
    pick_rollouts, tiny_n2m_checkpoint, tmp_path
):
    checkpoint = tmp_path / "run.pt"
    shutil.copy(tiny_n2m_checkpoint, checkpoint)
    metrics = checkpoint.with_suffix(".metrics.json")
    metrics.write_text(json.dumps({"train_rollouts": [0], "val_rollouts": []}))
    rows = evaluate_module.evaluate(checkpoint, pick_rollouts, "unseen", views=1)["predictions"]
    assert {row["rollout"] for row in rows} == {1}
    metrics.write_text(json.dumps({"train_rollouts": [0], "val_rollouts": [1]}))
    with pytest.raises(UserError, match="no held-out successful rollouts"):
        evaluate_module.evaluate(checkpoint, pick_rollouts, "unseen", views=1)


def test_an_ensembles_unseen_rollouts_are_those_no_member_used(
    pick_rollouts, tiny_n2m_checkpoint, tmp_path
):
    first, second = tmp_path / "a.pt", tmp_path / "b.pt"
    for path in (first, second):
        shutil.copy(tiny_n2m_checkpoint, path)
    first.with_suffix(".metrics.json").write_text(
        json.dumps({"train_rollouts": [0], "val_rollouts": []})
    )
    second.with_suffix(".metrics.json").write_text(
        json.dumps({"train_rollouts": [], "val_rollouts": []})
    )
    result = evaluate_module.evaluate(first, pick_rollouts, "unseen", views=1, ensemble=[second])
    assert {row["rollout"] for row in result["predictions"]} == {1}
    assert result["summary"]["ensemble"] == [str(second)]
    second.with_suffix(".metrics.json").write_text(
        json.dumps({"train_rollouts": [], "val_rollouts": [1]})
    )
    with pytest.raises(UserError, match="no held-out successful rollouts"):
        evaluate_module.evaluate(first, pick_rollouts, "unseen", views=1, ensemble=[second])
    second.with_suffix(".metrics.json").unlink()
    with pytest.raises(UserError, match="b.metrics.json"):
        evaluate_module.evaluate(first, pick_rollouts, "unseen", views=1, ensemble=[second])


def test_an_ensemble_is_refused_on_a_validation_split_or_when_it_does_not_fit(
    pick_rollouts, tiny_n2m_checkpoint, tmp_path
):
    first, second = tmp_path / "a.pt", tmp_path / "b.pt"
    for path in (first, second):
        shutil.copy(tiny_n2m_checkpoint, path)
        path.with_suffix(".config.json").write_text(json.dumps({"data": str(pick_rollouts)}))
    first.with_suffix(".metrics.json").write_text(
        json.dumps({"train_rollouts": [0], "val_rollouts": [1]})
    )
    # A member that trained on the judged rollout is refused; one that shares the split is not.
    second.with_suffix(".metrics.json").write_text(
        json.dumps({"train_rollouts": [0, 1], "val_rollouts": []})
    )
    with pytest.raises(UserError, match="--rollouts val with --ensemble: .*b.pt"):
        evaluate_module.evaluate(first, pick_rollouts, "val", views=1, ensemble=[second])
    second.with_suffix(".metrics.json").write_text(
        json.dumps({"train_rollouts": [0], "val_rollouts": [1]})
    )
    rows = evaluate_module.evaluate(first, pick_rollouts, "val", views=1, ensemble=[second])
    assert {row["rollout"] for row in rows["predictions"]} == {1}
    # Trained on another rollout directory: its indices say nothing about these scenes.
    second.with_suffix(".config.json").write_text(json.dumps({"data": "elsewhere"}))
    with pytest.raises(UserError, match="--rollouts val with --ensemble"):
        evaluate_module.evaluate(first, pick_rollouts, "val", views=1, ensemble=[second])
    with pytest.raises(UserError, match="lists a checkpoint twice"):
        evaluate_module.evaluate(
            tiny_n2m_checkpoint, pick_rollouts, "all", ensemble=[tiny_n2m_checkpoint]
        )
