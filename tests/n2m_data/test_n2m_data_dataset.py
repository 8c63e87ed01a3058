"""Rollout files, the manifest, and the training Dataset (split, determinism, bad files)."""

import json
import pickle

import numpy as np
import pytest
import torch

from n2m_drake.n2m.data.augment import AugmentConfig, se2_compose
from n2m_drake.n2m.data.dataset import N2MDataset, first_scenes, split_rollouts
from n2m_drake.n2m.data.loader import EpochSampler, make_dataloader, one_thread_beside_workers
from n2m_drake.n2m.data.rollouts import (
    RolloutFormatError,
    load_rollout,
    load_rollouts,
    read_manifest,
)
from n2m_drake.n2m.data.view_cache import ViewIndices

CONFIG = AugmentConfig(num_viewpoints=24)


def test_rollout_file_round_trip(tmp_path, rollout_factory):
    (original,) = rollout_factory(tmp_path, 1)
    loaded = load_rollout(tmp_path / "rollout_00000.npz")
    np.testing.assert_array_equal(loaded.cloud.xyz, original.cloud.xyz)
    np.testing.assert_array_equal(loaded.cloud.rgb, original.cloud.rgb)
    np.testing.assert_array_equal(loaded.X_WB, original.X_WB)
    np.testing.assert_array_equal(loaded.camera.X_BC, original.camera.X_BC)
    assert loaded.camera.intrinsics == original.camera.intrinsics
    assert (loaded.index, loaded.seed, loaded.success) == (0, 100, True)
    assert loaded.metadata == original.metadata
    manifest = read_manifest(tmp_path)
    assert manifest["rollouts"][0]["file"] == "rollout_00000.npz"


@pytest.mark.parametrize("damage", ["truncate", "garbage", "missing_key", "version"])
def test_bad_rollout_file_gives_a_clear_error(tmp_path, rollout_factory, damage):
    rollout_factory(tmp_path, 1)
    path = tmp_path / "rollout_00000.npz"
    if damage == "truncate":
        path.write_bytes(path.read_bytes()[:5000])
    elif damage == "garbage":
        path.write_bytes(b"not a zip file at all")
    else:
        with np.load(path) as data:
            arrays = dict(data)
        if damage == "missing_key":
            del arrays["xyz"]
        else:
            arrays["format_version"] = np.int64(99)
        np.savez(path, **arrays)
    with pytest.raises(RolloutFormatError, match="rollout_00000.npz"):
        load_rollout(path)


def test_corrupt_file_strict_raises_lenient_loads_the_rest(tmp_path, rollout_factory):
    rollout_factory(tmp_path, 4)
    bad = tmp_path / "rollout_00002.npz"
    bad.write_bytes(bad.read_bytes()[:3000])
    with pytest.raises(RolloutFormatError, match="rollout_00002.npz: corrupt or truncated"):
        load_rollouts(tmp_path)
    rollouts, errors = load_rollouts(tmp_path, lenient=True)
    assert [r.index for r in rollouts] == [0, 1, 3] and len(errors) == 1
    with pytest.raises(RolloutFormatError, match="rollout_00002.npz"):
        N2MDataset(tmp_path, split="all", config=CONFIG)
    with pytest.warns(UserWarning, match="rollout_00002.npz"):
        dataset = N2MDataset(tmp_path, split="all", config=CONFIG, lenient=True)
    assert dataset.rollout_indices == [0, 1, 3] and len(dataset.errors) == 1
    assert len(dataset) > 0 and dataset[0]["cloud"].shape == (8192, 6)


def test_bad_manifest_is_named(tmp_path, rollout_factory):
    with pytest.raises(RolloutFormatError, match="no manifest"):
        read_manifest(tmp_path)
    rollout_factory(tmp_path, 1)
    (tmp_path / "manifest.json").write_text("{ truncated")
    with pytest.raises(RolloutFormatError, match="corrupt manifest"):
        N2MDataset(tmp_path)


def test_split_is_by_rollout(tmp_path, rollout_factory):
    rollout_factory(tmp_path, 5, fail_every=5)  # rollout 4 fails: not a label
    train = N2MDataset(tmp_path, split="train", val_fraction=0.4, config=CONFIG)
    val = N2MDataset(tmp_path, split="val", val_fraction=0.4, config=CONFIG)
    assert set(train.rollout_indices).isdisjoint(val.rollout_indices)
    assert sorted(train.rollout_indices + val.rollout_indices) == [0, 1, 2, 3]
    assert len(val.rollout_indices) == 2
    assert {int(val[i]["rollout"]) for i in range(len(val))} == set(val.rollout_indices)
    a, b = split_rollouts(list(range(10)), 0.2, seed=3)
    assert (a, b) == split_rollouts(list(range(10)), 0.2, seed=3) and len(b) == 2


def test_outcome_selects_failed_rollouts_for_pretraining(tmp_path, rollout_factory):
    rollout_factory(tmp_path, 6, fail_every=3)  # rollouts 2 and 5 fail

    def indices(outcome):
        return N2MDataset(tmp_path, split="all", config=CONFIG, outcome=outcome).rollout_indices

    assert indices("success") == [0, 1, 3, 4]
    assert indices("failure") == [2, 5]
    assert indices("any") == list(range(6))
    with pytest.raises(ValueError, match="outcome"):
        N2MDataset(tmp_path, outcome="won")


def test_items_are_deterministic_and_labels_round_trip(tmp_path, rollout_factory):
    rollouts = rollout_factory(tmp_path, 2)
    a = N2MDataset(tmp_path, split="all", config=CONFIG)
    b = N2MDataset(tmp_path, split="all", config=CONFIG)
    assert len(a) == len(b) > 0
    for i in (0, len(a) - 1):
        x, y = a[i], b[i]
        assert torch.equal(x["cloud"], y["cloud"]) and torch.equal(x["label"], y["label"])
        label_W = rollouts[int(x["rollout"])].X_WB
        np.testing.assert_allclose(
            se2_compose(x["X_WF"].numpy(), x["label"].numpy().astype(np.float64)),
            label_W,
            atol=2e-6,
        )
    a.set_epoch(1)
    assert not torch.equal(a[0]["cloud"], b[0]["cloud"])
    other = N2MDataset(tmp_path, split="all", config=AugmentConfig(num_viewpoints=24, seed=7))
    assert not np.array_equal(other.views[0].candidates, b.views[0].candidates)
    batch = next(iter(make_dataloader(a, batch_size=4)))
    assert batch["cloud"].shape == (4, 8192, 6) and batch["label"].shape == (4, 3)
    assert batch["cloud"].dtype == torch.float32 and batch["label"].dtype == torch.float32


def test_viewpoint_cache(tmp_path, rollout_factory):
    data, cache = tmp_path / "data", tmp_path / "cache"
    rollout_factory(data, 2)
    first = N2MDataset(data, split="all", config=CONFIG, cache_dir=cache)
    files = sorted(cache.glob("*.npz"))
    assert len(files) == 2
    second = N2MDataset(data, split="all", config=CONFIG, cache_dir=cache)
    for v, w in zip(first.views, second.views, strict=True):
        np.testing.assert_array_equal(v.poses_WB, w.poses_WB)
    files[0].write_bytes(b"broken")  # a bad cache entry is recomputed, not fatal
    third = N2MDataset(data, split="all", config=CONFIG, cache_dir=cache)
    np.testing.assert_array_equal(third.views[0].poses_WB, first.views[0].poses_WB)
    # Another viewpoint config gets its own entries.
    N2MDataset(data, split="all", config=AugmentConfig(num_viewpoints=10), cache_dir=cache)
    assert len(list(cache.glob("*.npz"))) == 4
    assert json.loads((data / "manifest.json").read_text())["format_version"] == 1


def test_dataloader_workers_follow_the_epoch(tmp_path, rollout_factory):
    rollout_factory(tmp_path, 1)
    dataset = N2MDataset(tmp_path, split="all", config=CONFIG)
    for epoch in (0, 1):
        dataset.set_epoch(epoch)
        loader = make_dataloader(dataset, batch_size=2, shuffle=False, num_workers=1)
        batch = next(iter(loader))
        assert torch.equal(batch["cloud"][1], dataset[1]["cloud"])


def test_one_thread_beside_workers_restores_the_thread_count():

    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        with one_thread_beside_workers(2):
            assert torch.get_num_threads() == 1
        assert torch.get_num_threads() == 2
        with one_thread_beside_workers(0):
            assert torch.get_num_threads() == 2
        with pytest.raises(RuntimeError), one_thread_beside_workers(1):
            raise RuntimeError("a failed epoch")
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


def test_epoch_sampler_carries_the_epoch_and_is_seeded():

    sampler = EpochSampler(100, 30, seed=4)
    sampler.set_epoch(2)
    first = list(sampler)
    assert len(first) == len(sampler) == 30
    assert {e for e, _ in first} == {2} and len({i for _, i in first}) == 30
    assert list(sampler) == first  # the same (seed, epoch): the same draw
    sampler.set_epoch(3)
    assert [i for _, i in sampler] != [i for _, i in first]
    assert len(list(EpochSampler(10, None, seed=0))) == 10


def test_grouped_sampler_yields_each_rollouts_views_in_pairs():

    groups = [0] * 5 + [1] * 4 + [2] * 7  # odd counts: one view of 0 and of 2 left out
    sampler = EpochSampler(len(groups), None, seed=1, groups=groups, group_size=2)
    assert len(sampler) == 4 + 4 + 6
    sampler.set_epoch(0)
    order = [i for _, i in sampler]
    assert len(order) == len(set(order)) == len(sampler)
    pairs = [order[j : j + 2] for j in range(0, len(order), 2)]
    assert all(groups[a] == groups[b] for a, b in pairs)
    assert [i for _, i in sampler] == order  # seeded
    sampler.set_epoch(1)
    assert [i for _, i in sampler] != order
    capped = EpochSampler(len(groups), 7, seed=1, groups=groups, group_size=2)
    assert len(capped) == 6 and len(list(capped)) == 6  # whole pairs only
    with pytest.raises(ValueError, match="one group per item"):
        EpochSampler(4, None, group_size=2)


def test_no_viewpoint_augmentation_uses_the_capture_poses(tmp_path, rollout_factory):
    offsets = [[-0.4, 0.0, 0.0], [-0.3, 0.2, 0.1], [-0.3, -0.2, -0.1]]
    rollouts = rollout_factory(tmp_path / "a", 2, capture_offsets=offsets)
    data = N2MDataset(tmp_path / "a", split="all", config=AugmentConfig(num_viewpoints=0))
    for rollout, views in zip(rollouts, data.views, strict=True):
        np.testing.assert_allclose(views.candidates, rollout.metadata["capture_poses_W"])
    assert 0 < len(data) <= 2 * len(offsets)
    sample = data[0]
    label_W = rollouts[int(sample["rollout"])].X_WB
    np.testing.assert_allclose(
        se2_compose(sample["X_WF"].numpy(), sample["label"].numpy().astype(np.float64)),
        label_W,
        atol=2e-6,
    )
    rollout_factory(tmp_path / "b", 1)  # captured at the start pose: no capture poses recorded
    with pytest.raises(ValueError, match=r"rollout_00000\.npz: num_viewpoints 0"):
        N2MDataset(tmp_path / "b", split="all", config=AugmentConfig(num_viewpoints=0))
    with pytest.raises(ValueError, match="num_viewpoints must be >= 0"):
        AugmentConfig(num_viewpoints=-1)


def test_first_scenes_takes_each_scenes_share_in_index_order():
    manifest = {"collect": {"scenes": {"vary": "layout", "count": 3, "per_scene": 2}}}
    scenes = [0, 0, 1, 0, 1, 1, 2, 2]  # scene 0 got one extra (a trial in flight), 1 too
    entries = [{"index": i, "scene": k} for i, k in enumerate(scenes)]
    assert [e["index"] for e in first_scenes(entries, manifest, 2, "d")] == [0, 1, 2, 4]
    assert len(first_scenes(entries, manifest, 3, "d")) == 6
    with pytest.raises(ValueError, match="> the 3 scenes"):
        first_scenes(entries, manifest, 4, "d")
    with pytest.raises(ValueError, match="collect --scenes"):
        first_scenes(entries, {"collect": {}}, 1, "d")
    with pytest.raises(ValueError, match=r"scene\(s\) \[2\] hold fewer than 2"):
        first_scenes(entries[:-1], manifest, 3, "d")


def _items(dataset, indices=(0, 3, 7)):
    return [dataset[i]["cloud"] for i in indices]


def test_cached_view_indices_give_the_samples_rendering_gives(tmp_path, rollout_factory):
    data, cache = tmp_path / "data", tmp_path / "cache"
    rollout_factory(data, 2)
    rendered = N2MDataset(data, split="all", config=CONFIG)  # no cache: every item rendered
    cached = N2MDataset(data, split="all", config=CONFIG, cache_dir=cache)
    assert all(v is not None for v in cached._view_indices)
    assert len(list(cache.glob("*.indices.npy"))) == len(list(cache.glob("*.offsets.npy"))) == 2
    for a, b in zip(_items(rendered), _items(cached), strict=True):
        assert torch.equal(a, b)  # bit-identical: the render's exact indices, in its order
    r, k = 1, 2
    np.testing.assert_array_equal(rendered.view_cloud(r, k).xyz, cached.view_cloud(r, k).xyz)
    # Read back from disk by a second dataset; pickled (as a spawned worker gets it) without
    # the memory map, which the copy reopens; through a loader worker.
    again = N2MDataset(data, split="all", config=CONFIG, cache_dir=cache)
    copied = pickle.loads(pickle.dumps(again))
    assert all(v._indices is None for v in copied._view_indices)
    for a, b, c in zip(_items(rendered), _items(again), _items(copied), strict=True):
        assert torch.equal(a, b) and torch.equal(a, c)
    loader = make_dataloader(again, batch_size=2, num_workers=1)
    batch = next(iter(loader))["cloud"]
    assert batch.shape == (2, 8192, 6) and torch.isfinite(batch).all()


@pytest.mark.parametrize("damage", ["truncate_indices", "delete_offsets", "selection_only"])
def test_a_damaged_or_missing_view_index_entry_is_recomputed(tmp_path, rollout_factory, damage):
    data, cache = tmp_path / "data", tmp_path / "cache"
    rollout_factory(data, 1)
    reference = _items(N2MDataset(data, split="all", config=CONFIG))
    N2MDataset(data, split="all", config=CONFIG, cache_dir=cache)
    (indices,) = cache.glob("*.indices.npy")
    (offsets,) = cache.glob("*.offsets.npy")
    if damage == "truncate_indices":
        indices.write_bytes(indices.read_bytes()[: indices.stat().st_size // 2])
    elif damage == "delete_offsets":
        offsets.unlink()
    else:  # a selection cached before view indices were: completed from its kept poses
        indices.unlink()
        offsets.unlink()
    recovered = N2MDataset(data, split="all", config=CONFIG, cache_dir=cache)
    for a, b in zip(reference, _items(recovered), strict=True):
        assert torch.equal(a, b)
    key = indices.name.split("_render")[0]
    assert ViewIndices.read(cache, key, len(recovered.views[0].poses_WB)) is not None


def test_an_unwritable_view_cache_warns_and_renders(tmp_path, rollout_factory, monkeypatch):
    data, cache = tmp_path / "data", tmp_path / "cache"
    rollout_factory(data, 1)
    reference = _items(N2MDataset(data, split="all", config=CONFIG))

    def full_disk(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr("n2m_drake.n2m.data.view_cache.write_atomic", full_disk)
    with pytest.warns(UserWarning, match="cannot cache"):
        dataset = N2MDataset(data, split="all", config=CONFIG, cache_dir=cache)
    assert dataset._view_indices == [None]
    for a, b in zip(reference, _items(dataset), strict=True):
        assert torch.equal(a, b)


def test_pixel_snapped_views_cache_no_indices(tmp_path, rollout_factory):
    data, cache = tmp_path / "data", tmp_path / "cache"
    rollout_factory(data, 1)
    snapped = AugmentConfig(num_viewpoints=24, snap_to_pixel_rays=True)
    dataset = N2MDataset(data, split="all", config=snapped, cache_dir=cache)
    assert dataset._view_indices == [None]
    assert not list(cache.glob("*.indices.npy"))
    assert dataset[0]["cloud"].shape == (8192, 6)  # rendered, with its pixels
