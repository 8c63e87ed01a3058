"""N2M inference, the N2MPredictor and its LeafSystem adapter, on synthetic scenes."""

import dataclasses

import numpy as np
import pytest
import torch
from pydrake.systems.framework import DiagramBuilder

from n2m_drake.n2m.data.augment import AugmentConfig, se2_apply, se2_compose
from n2m_drake.n2m.encoders import PointNetConfig
from n2m_drake.n2m.frames import frames_B, in_frames
from n2m_drake.n2m.gmm import GMMHeadConfig, GMMParams
from n2m_drake.n2m.inference import InferenceConfig, N2MInference
from n2m_drake.n2m.model import ModelConfig, build_model, save_checkpoint
from n2m_drake.perception.cloud import PointCloudXYZRGB
from n2m_drake.perception.occupancy import Footprint, FootprintChecker, OccupancyGrid
from n2m_drake.predictors import make_predictor
from n2m_drake.predictors.base import Observation
from n2m_drake.predictors.config import N2M
from n2m_drake.predictors.system import PredictorSystem

CONFIG = ModelConfig(
    encoder=PointNetConfig(num_points=256, dims=(32, 64)),
    head=GMMHeadConfig(hidden_dims=(64,), init_std=(0.4, 0.4, 0.3)),
)
X_WB = np.array([1.3, 0.0, 0.0])


def model_aiming_at(pose_B, seed=0):
    """A model whose mixture (before training) sits at `pose_B` in the base frame."""
    model = build_model(CONFIG, seed=seed)
    model.head.initialize_from_poses(np.asarray(pose_B, dtype=float)[None].repeat(4, 0))
    model.head.s0_diag.copy_(torch.log(torch.tensor([0.4, 0.4, 0.3]) ** 2))
    return model


def independent_free(cloud, pose) -> bool:
    grid = OccupancyGrid.from_cloud(cloud, resolution_m=0.02)
    return bool(FootprintChecker(grid, Footprint()).are_free(np.asarray(pose)[None])[0])


def test_mode_mean_first_when_free(scene):
    cloud, *_ = scene
    inference = N2MInference(model_aiming_at([-0.3, 0.2, 0.1]), InferenceConfig(num_points=2048))
    result = inference.predict(cloud, X_WB)
    assert result.collision_free and result.candidates_tried == 1
    np.testing.assert_allclose(result.X_WB, result.means_W[0], atol=1e-6)
    assert result.means_W[0] == pytest.approx([1.0, 0.2, 0.1], abs=0.05)  # world = X_WB ∘ mean
    assert set(result.timing_ms) == {"filter", "forward", "sampling", "footprint", "total"}


def test_reported_covariances_are_the_mixtures_in_mode_order(scene):
    cloud, *_ = scene
    model = build_model(dataclasses.replace(CONFIG, head=GMMHeadConfig(num_components=2)), seed=3)
    result = N2MInference(model, InferenceConfig(num_points=2048)).predict(cloud, X_WB)
    order = result.mixture.mode_order()[0].numpy()
    expected = torch.linalg.matrix_exp(result.mixture.S[0].double()).numpy()[order]  # expm(S)
    np.testing.assert_allclose(result.covariances, expected, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(result.weights, result.mixture.weights[0].numpy()[order])
    assert result.weights[0] >= result.weights[1]


@pytest.mark.parametrize("seed", range(4))
def test_sampler_never_returns_a_colliding_footprint(scene, seed):
    cloud, *_ = scene
    # Mean under the table (world x ≈ 2.0): it collides, so samples must be searched.
    inference = N2MInference(
        model_aiming_at([0.7, 0.0, 0.0], seed), InferenceConfig(num_points=2048, seed=seed)
    )
    result = inference.predict(cloud, X_WB)
    assert not independent_free(cloud, result.candidates_W[0])
    assert result.collision_free and result.candidates_tried > 1
    assert independent_free(cloud, result.X_WB)
    for pose in result.candidates_W[: result.candidates_tried - 1]:
        assert not independent_free(cloud, pose)


def test_no_free_candidate_is_reported(scene):
    cloud, *_ = scene
    xs, ys = np.meshgrid(np.arange(-4, 4, 0.02), np.arange(-4, 4, 0.02))
    clutter = np.column_stack([xs.ravel(), ys.ravel(), np.full(xs.size, 0.5)])
    blocked = PointCloudXYZRGB.concatenate(
        [cloud, PointCloudXYZRGB(clutter.astype(np.float32), np.zeros_like(clutter, np.uint8))]
    )
    inference = N2MInference(model_aiming_at([0.0, 0.0, 0.0]), InferenceConfig(num_points=2048))
    result = inference.predict(blocked, X_WB)
    assert not result.collision_free
    assert result.candidates_tried == len(result.candidates_W) == 1 + 100 + 100  # + 2σ round


def test_a_widened_round_finds_a_free_pose_when_the_narrow_mixture_has_none(scene):
    cloud, *_ = scene
    # The mode under the table (world x ≈ 2.0) with σ = 2 cm: no mixture draw is free.
    model = model_aiming_at([0.7, 0.0, 0.0])
    model.head.s0_diag.copy_(torch.log(torch.tensor([0.02, 0.02, 0.02]) ** 2))
    narrow = InferenceConfig(num_points=2048, fallback_sigma_scales=())
    assert not N2MInference(model, narrow).predict(cloud, X_WB).collision_free
    wide = dataclasses.replace(narrow, fallback_sigma_scales=(2.0, 40.0))
    result = N2MInference(model, wide).predict(cloud, X_WB)
    assert result.collision_free and independent_free(cloud, result.X_WB)
    # found in the 40× round, after the mode, the narrow round and the 2× round
    assert result.candidates_tried > 1 + 100 + 100 and len(result.candidates_W) == 1 + 3 * 100
    for pose in result.candidates_W[: result.candidates_tried - 1]:
        assert not independent_free(cloud, pose)


def test_same_input_same_pose_and_empty_cloud_error(scene):
    cloud, *_ = scene
    inference = N2MInference(model_aiming_at([0.7, 0.0, 0.0]), InferenceConfig(num_points=2048))
    a, b = inference.predict(cloud, X_WB), inference.predict(cloud, X_WB)
    np.testing.assert_array_equal(a.X_WB, b.X_WB)
    with pytest.raises(ValueError, match="empty"):
        inference.predict(PointCloudXYZRGB.empty(), X_WB)


def test_the_network_runs_on_the_configured_threads_and_the_setting_is_restored(scene):
    import torch

    cloud, *_ = scene
    seen = []
    inference = N2MInference(model_aiming_at([0.7, 0.0, 0.0]), InferenceConfig(num_points=2048))
    forward = inference.model.forward
    inference.model.forward = lambda *a, **k: (
        seen.append(torch.get_num_threads()) or forward(*a, **k)
    )
    previous = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        inference.predict(cloud, X_WB)
        assert seen == [1] and torch.get_num_threads() == 2
        inference.config = dataclasses.replace(inference.config, num_threads=None)
        inference.predict(cloud, X_WB)
        assert seen == [1, 2]
    finally:
        torch.set_num_threads(previous)
    with pytest.raises(ValueError, match="num_threads"):
        InferenceConfig(num_threads=0)


def write_checkpoint(path, task="synthetic", model=None):
    model = model or model_aiming_at([0.7, 0.0, 0.0])
    augment = dataclasses.asdict(AugmentConfig(num_points=2048))
    save_checkpoint(path, model, CONFIG, {"task": task, "augment": augment})
    return model


def test_predictor_matches_inference_and_checks_the_task(tmp_path, scene):
    cloud, *_ = scene
    model = write_checkpoint(tmp_path / "n2m.pt")
    predictor = make_predictor(N2M(checkpoint=str(tmp_path / "n2m.pt")), task="synthetic")
    prediction = predictor.predict(Observation(cloud, X_WB))
    expected = N2MInference(model, InferenceConfig(num_points=2048)).predict(cloud, X_WB)
    np.testing.assert_allclose(prediction.X_WB, expected.X_WB, atol=1e-9)
    assert prediction.collision_free and prediction.candidates_tried == expected.candidates_tried
    # The draw order is one field of the option.
    hashed = make_predictor(N2M(checkpoint=str(tmp_path / "n2m.pt"), draw_order="world_hash"))
    config = InferenceConfig(num_points=2048, draw_order="world_hash")
    np.testing.assert_array_equal(
        hashed.inference.preprocess(cloud, X_WB),
        N2MInference(model, config).preprocess(cloud, X_WB),
    )
    with pytest.raises(ValueError, match="trained for task 'synthetic', not 'pick'"):
        make_predictor(N2M(checkpoint=str(tmp_path / "n2m.pt")), task="pick")
    with pytest.raises(FileNotFoundError):
        make_predictor(N2M(checkpoint=str(tmp_path / "missing.pt")))


def test_leaf_system_outputs_the_plain_predictors_pose(tmp_path, scene):
    cloud, *_ = scene
    write_checkpoint(tmp_path / "n2m.pt")
    predictor = make_predictor(N2M(checkpoint=str(tmp_path / "n2m.pt")))
    builder = DiagramBuilder()
    system = builder.AddSystem(PredictorSystem(predictor))
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    sub = system.GetMyContextFromRoot(context)
    system.GetInputPort("point_cloud").FixValue(sub, cloud.to_drake())
    system.GetInputPort("base.pose_measured").FixValue(sub, X_WB)
    pose = system.GetOutputPort("target_pose").Eval(sub)
    # The Drake cloud stores float32 xyz, as the plain cloud does: the same pose.
    plain = predictor.predict(Observation(PointCloudXYZRGB.from_drake(cloud.to_drake()), X_WB))
    np.testing.assert_allclose(pose, plain.X_WB, atol=1e-9)
    prediction = system.GetOutputPort("prediction").Eval(sub)
    assert prediction.collision_free and "timing_ms" in prediction.diagnostics


def test_inference_copy_gives_the_models_outputs_and_leaves_it_alone(scene):
    from n2m_drake.n2m.inference import _for_inference

    model = model_aiming_at([0.4, -0.1, 0.2])
    fast = _for_inference(model, bf16=True)
    assert all(p.dtype == torch.float32 for p in model.parameters())
    cloud, *_ = scene
    points = N2MInference(model, InferenceConfig(num_points=2048)).preprocess(cloud, X_WB)
    groups = model.group([points])
    x = torch.from_numpy(points)[None]
    with torch.inference_mode(), torch.autocast("cpu", torch.bfloat16):
        a, b = model.eval()(x, groups), fast(x, groups)
    torch.testing.assert_close(a.means, b.means, rtol=0, atol=0)
    torch.testing.assert_close(a.S, b.S, rtol=0, atol=0)


def test_frames_are_a_centred_set_of_small_displacements():
    X_BF = frames_B(5, 0.15, 15.0)
    np.testing.assert_array_equal(X_BF[0], [0.0, 0.0, 0.0])
    np.testing.assert_allclose(np.linalg.norm(X_BF[1:, :2], axis=1), 0.15)
    np.testing.assert_allclose(np.degrees(X_BF[1:, 2]), [15.0, -15.0, 15.0, -15.0])
    np.testing.assert_allclose(X_BF.sum(axis=0), 0.0, atol=1e-12)
    assert frames_B(1, 0.15, 15.0).shape == (1, 3)


def test_frames_are_the_views_from_the_displaced_bases(scene):
    cloud, *_ = scene
    inference = N2MInference(model_aiming_at([0.5, -0.2, 0.3]), InferenceConfig(num_points=2048))
    draws = inference.draws(cloud, X_WB, 2)
    groups = inference.model.group(list(draws))
    X_BF = frames_B(3, 0.2, 20.0)
    points, repeated, member_X_BF = in_frames(draws, groups, X_BF)
    assert points.shape == (6, 2048, 6) and member_X_BF.shape == (6, 3)
    for k in range(3):
        # Member (frame k, draw d) is draw d as observed from the base pose X_WB ∘ X_BF_k:
        # the same world cloud, the same voxels drawn, expressed in the displaced base frame.
        displaced = inference.draws(cloud, se2_compose(X_WB, X_BF[k]), 2)
        np.testing.assert_allclose(points[2 * k : 2 * k + 2], displaced, atol=2e-5)
        np.testing.assert_allclose(member_X_BF[2 * k : 2 * k + 2], X_BF[[k, k]], atol=1e-6)
        for level in range(groups.num_levels):
            np.testing.assert_array_equal(
                repeated.centers[level][2 * k + 1], groups.centers[level][1]
            )


def test_frames_average_the_predictions_mapped_back_to_the_base(scene):
    cloud, *_ = scene
    # An (untrained) model that puts the pose 0.5 m ahead whatever it sees: the frames' mapped
    # back predictions then differ by the displacements' rotations of that offset.
    model = model_aiming_at([0.5, -0.2, 0.3])
    config = InferenceConfig(num_points=2048, num_frames=5, frame_radius_m=0.2, frame_yaw_deg=20)
    result = N2MInference(model, config).predict(cloud, X_WB)
    # Each frame alone: the one-frame prediction from the displaced base, in world.
    one = N2MInference(model, InferenceConfig(num_points=2048))
    members = []
    for X_BF in frames_B(5, 0.2, 20.0):
        X_WF = se2_compose(X_WB, X_BF)
        mixture = one.predict(cloud, X_WF).mixture
        members.append(mixture.in_frame(torch.tensor(X_WF[None], dtype=torch.float32)))
    stacked = GMMParams(
        torch.cat([m.log_weights for m in members]),
        torch.cat([m.means for m in members]),
        torch.cat([m.S for m in members]),
    )
    expected = stacked.aligned_to_first().average_over_batch()
    order = expected.mode_order()[0].numpy()
    np.testing.assert_allclose(
        result.means_W, expected.mode_means(order[None])[0].numpy(), atol=2e-3
    )
    assert not np.allclose(result.means_W[0], one.predict(cloud, X_WB).means_W[0], atol=2e-3)
    with pytest.raises(ValueError, match="num_frames must be >= 1"):
        InferenceConfig(num_frames=0)


def test_an_isolated_point_stays_an_outlier_when_the_draw_repeats():
    # 2 cm voxels of a 10 cm blob (~125) and one point 1 m away: 2048 draws repeat each voxel
    # ~16 times, and the copies of the lone voxel must not count as its neighbours.
    rng = np.random.default_rng(0)
    xyz = np.concatenate([rng.uniform(0.0, 0.1, (3000, 3)), [[1.0, 1.0, 0.5]]])
    cloud = PointCloudXYZRGB(xyz + [2.0, 0.0, 0.3], np.full((len(xyz), 3), 128, np.uint8))
    inference = N2MInference(model_aiming_at([0.0, 0.0, 0.0]), InferenceConfig(num_points=2048))
    points = inference.preprocess(cloud, np.zeros(3))
    assert len(points) == 2048 and np.abs(points[:, :3] - [2.05, 0.05, 0.35]).max() < 0.1


def test_several_draws_run_as_one_batch_and_average(scene):
    cloud, *_ = scene
    model = model_aiming_at([0.5, -0.2, 0.3])
    one = N2MInference(model, InferenceConfig(num_points=2048))
    three = N2MInference(model, InferenceConfig(num_points=2048, num_draws=3))
    draws = three.draws(cloud, X_WB)
    assert draws.shape == (3, 2048, 6)
    # The first draw is the single-draw input; the others are different draws.
    np.testing.assert_array_equal(draws[0], one.preprocess(cloud, X_WB))
    assert not np.array_equal(draws[1], draws[0]) and not np.array_equal(draws[2], draws[1])
    with torch.inference_mode(), torch.autocast("cpu", torch.bfloat16, enabled=one.config.bf16):
        params = one.model(torch.from_numpy(draws), one.model.group(list(draws)))
    expected = params.average_over_batch().mode_means()[0, 0].numpy().astype(np.float64)
    result = three.predict(cloud, X_WB)
    np.testing.assert_allclose(result.means_W[0], se2_compose(X_WB, expected), atol=1e-5)
    assert result.X_WB == pytest.approx(three.predict(cloud, X_WB).X_WB)  # seeded
    with pytest.raises(ValueError, match="num_draws must be >= 1"):
        N2MInference(model, InferenceConfig(num_points=2048, num_draws=0)).predict(cloud, X_WB)


def test_an_ensemble_averages_its_members_mixtures_on_the_same_draws(scene):
    cloud, *_ = scene
    a, b = model_aiming_at([0.5, -0.2, 0.3]), model_aiming_at([0.9, 0.2, -0.1], seed=1)
    config = InferenceConfig(num_points=2048)
    alone_a = N2MInference(a, config).predict(cloud, X_WB)
    alone_b = N2MInference(b, config).predict(cloud, X_WB)
    both = N2MInference([a, b], config).predict(cloud, X_WB)
    # Every member sees the one draw; the mixtures are aligned and averaged component-wise.
    single = N2MInference(a, config)
    points = single.draws(cloud, X_WB)
    groups = single.model.group(list(points))
    with torch.inference_mode(), torch.autocast("cpu", torch.bfloat16, enabled=config.bf16):
        x = torch.from_numpy(points)
        members = GMMParams.concatenate([N2MInference(m, config).model(x, groups) for m in (a, b)])
    expected = members.aligned_to_first().average_over_batch()
    order = expected.mode_order()[0]
    mean_B = expected.mode_means(order[None])[0, 0].numpy().astype(np.float64)
    np.testing.assert_allclose(both.means_W[0], se2_compose(X_WB, mean_B), atol=1e-5)
    # ... which puts it between the members' own predictions (they aim 0.57 m apart).
    midpoint = (alone_a.means_W[0, :2] + alone_b.means_W[0, :2]) / 2
    assert np.linalg.norm(both.means_W[0, :2] - midpoint) < 0.1
    assert np.linalg.norm(alone_a.means_W[0, :2] - alone_b.means_W[0, :2]) > 0.4
    # Two copies of one model are that model.
    twice = N2MInference([a, a], config).predict(cloud, X_WB)
    np.testing.assert_allclose(twice.X_WB, alone_a.X_WB, atol=1e-6)


def test_an_ensemble_must_share_one_grouping():
    other = build_model(
        dataclasses.replace(CONFIG, encoder=PointNetConfig(num_points=128, dims=(32, 64)))
    )
    with pytest.raises(ValueError, match="group their clouds differently"):
        N2MInference([model_aiming_at([0.5, 0.0, 0.0]), other])
    with pytest.raises(ValueError, match="needs a model"):
        N2MInference([])


def test_concatenate_stacks_the_batches_and_refuses_mixed_sizes():
    def params(batch, k):
        return GMMParams.from_weights(
            torch.full((batch, k), 1.0 / k), torch.randn(batch, k, 3), torch.zeros(batch, k, 3, 3)
        )

    a, b = params(2, 3), params(1, 3)
    both = GMMParams.concatenate([a, b])
    assert both.batch_size == 3
    torch.testing.assert_close(both.means, torch.cat([a.means, b.means]))
    with pytest.raises(ValueError, match="differ in K"):
        GMMParams.concatenate([a, params(1, 2)])


def test_predictor_ensemble_runs_every_checkpoint_and_checks_each_task(tmp_path, scene):
    cloud, *_ = scene
    a = write_checkpoint(tmp_path / "a.pt")
    b = write_checkpoint(tmp_path / "b.pt", model=model_aiming_at([0.2, 0.3, 0.0], seed=1))
    config = N2M(checkpoint=str(tmp_path / "a.pt"), ensemble=[str(tmp_path / "b.pt")])
    prediction = make_predictor(config, task="synthetic").predict(Observation(cloud, X_WB))
    expected = N2MInference([a, b], InferenceConfig(num_points=2048)).predict(cloud, X_WB)
    np.testing.assert_allclose(prediction.X_WB, expected.X_WB, atol=1e-9)
    mode_W = prediction.diagnostics["best_mode_W"]
    np.testing.assert_allclose(mode_W, expected.means_W[0], atol=1e-9)
    alone = N2MInference(a, InferenceConfig(num_points=2048)).predict(cloud, X_WB)
    assert np.linalg.norm(mode_W[:2] - alone.means_W[0, :2]) > 0.2  # b pulls it 0.29 m
    write_checkpoint(tmp_path / "c.pt", task="close_door")
    with pytest.raises(ValueError, match=r"c.pt differs from .*a.pt in task"):
        make_predictor(
            N2M(checkpoint=str(tmp_path / "a.pt"), ensemble=[str(tmp_path / "c.pt")]),
            task="synthetic",
        )


def test_an_ensemble_with_frames_and_draws_is_its_members_in_any_order(scene):
    cloud, *_ = scene
    a, b = model_aiming_at([0.5, -0.2, 0.3]), model_aiming_at([0.9, 0.2, -0.1], seed=1)
    config = InferenceConfig(num_points=2048, num_draws=2, num_frames=3)
    alone = N2MInference(a, config).predict(cloud, X_WB)
    twice = N2MInference([a, a], config).predict(cloud, X_WB)
    np.testing.assert_allclose(twice.means_W, alone.means_W, atol=1e-5)
    ab = N2MInference([a, b], config).predict(cloud, X_WB)
    ba = N2MInference([b, a], config).predict(cloud, X_WB)
    np.testing.assert_allclose(ab.means_W, ba.means_W, atol=1e-5)
    # Each member's rows keep their own frames: the ensemble is the mean of the members' own
    # frame-and-draw averages (a frame given to the other member's row moves it ~2.5 cm).
    alone_b = N2MInference(b, config).predict(cloud, X_WB)
    midpoint = (alone.means_W[0, :2] + alone_b.means_W[0, :2]) / 2
    np.testing.assert_allclose(ab.means_W[0, :2], midpoint, atol=1e-4)


def test_load_ensemble_refuses_members_that_do_not_fit(tmp_path):
    from n2m_drake.n2m.ensemble import load_ensemble

    write_checkpoint(tmp_path / "a.pt")
    write_checkpoint(tmp_path / "b.pt", model=model_aiming_at([0.2, 0.3, 0.0], seed=1))
    assert len(load_ensemble([tmp_path / "a.pt", tmp_path / "b.pt"])) == 2
    with pytest.raises(ValueError, match="twice"):
        load_ensemble([tmp_path / "a.pt", tmp_path / "sub" / ".." / "a.pt"])
    write_checkpoint(tmp_path / "door.pt", task="close_door")
    with pytest.raises(ValueError, match="in task"):
        load_ensemble([tmp_path / "a.pt", tmp_path / "door.pt"])
    model = model_aiming_at([0.7, 0.0, 0.0])
    augment = dataclasses.asdict(AugmentConfig(num_points=2048, crop_radius_m=2.0))
    save_checkpoint(tmp_path / "crop.pt", model, CONFIG, {"task": "synthetic", "augment": augment})
    with pytest.raises(ValueError, match="in crop_radius_m"):
        load_ensemble([tmp_path / "a.pt", tmp_path / "crop.pt"])
    two = dataclasses.replace(CONFIG, head=dataclasses.replace(CONFIG.head, num_components=2))
    augment = dataclasses.asdict(AugmentConfig(num_points=2048))
    save_checkpoint(
        tmp_path / "k2.pt", build_model(two), two, {"task": "synthetic", "augment": augment}
    )
    with pytest.raises(ValueError, match="in num_components"):
        load_ensemble([tmp_path / "a.pt", tmp_path / "k2.pt"])


def test_a_world_hash_draw_takes_the_same_voxels_from_two_captures_of_one_scene():
    rng = np.random.default_rng(0)
    shared = rng.uniform([1.0, -0.5, 0.1], [1.6, 0.5, 0.6], (20000, 3))
    left = np.concatenate([shared, rng.uniform([1.0, 0.5, 0.1], [1.6, 0.9, 0.6], (8000, 3))])
    right = np.concatenate([shared, rng.uniform([1.0, -0.9, 0.1], [1.6, -0.5, 0.6], (8000, 3))])
    clouds = [PointCloudXYZRGB(x, np.full((len(x), 3), 100, np.uint8)) for x in (left, right)]
    poses = [np.array([0.0, 0.15, 0.1]), np.array([0.0, -0.15, -0.1])]
    model = model_aiming_at([0.0, 0.0, 0.0])

    def overlap(config):
        inference = N2MInference(model, config)
        a, b = (inference.preprocess(cl, X) for cl, X in zip(clouds, poses, strict=True))
        # A voxel's mean lies in the voxel: the world voxels each draw took.
        wa, wb = (
            {tuple(v) for v in np.floor(se2_apply(X, p[:, :3].astype(float)) / 0.02).astype(int)}
            for p, X in zip((a, b), poses, strict=True)
        )
        return len(wa & wb) / len(wa)

    random = overlap(InferenceConfig(num_points=4096))
    hashed = overlap(InferenceConfig(num_points=4096, draw_order="world_hash"))
    # Each cloud: ~20k voxels, ~3/4 of them shared; 4096 drawn. Two random draws share ~14 %
    # of their voxels, hashed draws every shared voxel both rank first (~71 %).
    assert random < 0.3 and hashed > 0.6, (random, hashed)
    # For one capture it is a draw like any other: seeded, and another seed draws others.
    one = N2MInference(model, InferenceConfig(num_points=4096, draw_order="world_hash"))
    np.testing.assert_array_equal(
        one.preprocess(clouds[0], poses[0]), one.preprocess(clouds[0], poses[0])
    )
    other = N2MInference(model, InferenceConfig(num_points=4096, draw_order="world_hash", seed=1))
    assert not np.array_equal(
        one.preprocess(clouds[0], poses[0]), other.preprocess(clouds[0], poses[0])
    )
    draws = N2MInference(
        model, InferenceConfig(num_points=4096, draw_order="world_hash", num_draws=2)
    )
    first, second = draws.draws(clouds[0], poses[0])
    np.testing.assert_array_equal(first, one.preprocess(clouds[0], poses[0]))
    assert not np.array_equal(first, second)
    # Fewer voxels than points: every voxel once, then repeats.
    few = N2MInference(model, InferenceConfig(num_points=16384, draw_order="world_hash"))
    assert len(few.preprocess(clouds[0], poses[0])) == 16384
    with pytest.raises(ValueError, match="draw_order must be one of"):
        InferenceConfig(draw_order="sorted")
    with pytest.raises(ValueError, match="needs a voxel filter"):
        InferenceConfig(draw_order="world_hash", voxel_m=0.0)
