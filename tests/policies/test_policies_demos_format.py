"""Demo format: round trip, resume bookkeeping, corrupt files."""

import numpy as np
import pytest

from n2m_drake.policies.demos import (
    DemoFormatError,
    DemoWriter,
    Episode,
    load_demos,
    load_episode,
    read_manifest,
)


def _episode(T=5, seed=3, success=True):
    rng = np.random.default_rng(seed)
    return Episode(
        images=rng.integers(0, 255, (T, 96, 96, 3), dtype=np.uint8),
        proprio=rng.normal(size=(T, 6)).astype(np.float32),
        actions=rng.normal(size=(T, 5)).astype(np.float32),
        X_WB=np.array([0.1, 0.2, 0.3]),
        seed=seed,
        success=success,
    )


def test_round_trip(tmp_path):
    writer = DemoWriter(tmp_path, "pick")
    ep = _episode()
    writer.add(0, ep)
    writer.add(1, _episode(seed=4, success=False))
    writer.add(2, None, info={"reason": "start_in_collision"})
    loaded = load_episode(tmp_path / "episode_00000.npz")
    np.testing.assert_array_equal(loaded.images, ep.images)
    np.testing.assert_array_equal(loaded.actions, ep.actions)
    assert loaded.seed == 3 and loaded.success
    episodes, errors = load_demos(tmp_path)
    assert len(episodes) == 1 and not errors
    all_episodes, _ = load_demos(tmp_path, successful_only=False)
    assert len(all_episodes) == 2
    # A new writer resumes from the manifest.
    assert DemoWriter(tmp_path, "pick").done_indices == {0, 1, 2}


def test_other_task_refuses_to_resume(tmp_path):
    DemoWriter(tmp_path, "pick").add(0, _episode())
    with pytest.raises(DemoFormatError, match="pick"):
        DemoWriter(tmp_path, "drop")


def test_corrupt_episode_is_a_clear_error_and_can_be_skipped(tmp_path):
    writer = DemoWriter(tmp_path, "pick")
    writer.add(0, _episode(seed=1))
    writer.add(1, _episode(seed=2))
    path = tmp_path / "episode_00001.npz"
    path.write_bytes(path.read_bytes()[:100])  # truncated
    with pytest.raises(DemoFormatError, match="episode_00001"):
        load_demos(tmp_path)
    episodes, errors = load_demos(tmp_path, skip_corrupt=True)
    assert len(episodes) == 1 and len(errors) == 1


def test_bad_manifest_and_shapes(tmp_path):
    with pytest.raises(DemoFormatError, match="no manifest"):
        read_manifest(tmp_path)
    (tmp_path / "manifest.json").write_text("{not json")
    with pytest.raises(DemoFormatError, match="corrupt manifest"):
        read_manifest(tmp_path)
    (tmp_path / "manifest.json").write_text("[1, 2]")  # JSON, but not a manifest
    with pytest.raises(DemoFormatError, match="format_version None"):
        read_manifest(tmp_path)
    with pytest.raises(DemoFormatError, match="actions"):
        Episode(
            images=np.zeros((3, 8, 8, 3), np.uint8),
            proprio=np.zeros((3, 6), np.float32),
            actions=np.zeros((3, 4), np.float32),
            X_WB=np.zeros(3),
            seed=0,
            success=True,
        )
