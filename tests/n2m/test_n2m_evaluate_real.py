"""n2m.evaluate judges what runs: the real head-camera capture at navigation poses in the
rollout's own scene, not a view re-rendered from the stitched cloud."""

import numpy as np
import pytest

from n2m_drake.n2m import evaluate as evaluate_module
from n2m_drake.n2m.data.collect import capture_poses, capture_scene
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


@pytest.fixture
def pick_rollouts(tmp_path):
    """Two 'successful' pick rollouts in real scenes (label: the reference pose; no policy
    run, the evaluation only needs the scene, S and the label)."""
    task = make_task("pick")
    writer = RolloutWriter(tmp_path / "data", "pick", "expert")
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
