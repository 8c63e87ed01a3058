"""The N2M training CLI and Point-MAE pretraining, on synthetic rollouts (no Drake)."""

import dataclasses
import json
import math

import numpy as np
import pytest
import torch

from n2m_drake.cli import UserError
from n2m_drake.cpu import native_bf16
from n2m_drake.n2m import pretrain as pretrain_module
from n2m_drake.n2m import train as train_module
from n2m_drake.n2m.data.augment import AugmentConfig
from n2m_drake.n2m.encoders import PointNetConfig, encoder_config
from n2m_drake.n2m.fitting import TrainConfig
from n2m_drake.n2m.gmm import GMMHeadConfig
from n2m_drake.n2m.model import ModelConfig, build_model, load_checkpoint

SMALL = ModelConfig(
    encoder=PointNetConfig(num_points=256, dims=(32, 64)), head=GMMHeadConfig(hidden_dims=(64,))
)


def small_config(data, **overrides) -> train_module.RunConfig:
    values = dict(
        task="synthetic",
        data=str(data),
        model=SMALL,
        optim=TrainConfig(lr=3e-3, warmup_steps=2),
        augment=AugmentConfig(num_viewpoints=12, num_points=1024),
        epochs=3,
        batch_size=4,
        max_items_per_epoch=16,
        num_workers=0,
        max_minutes=None,
    )
    values.update(overrides)
    return train_module.RunConfig(**values)


def test_debug_cli_writes_a_complete_run_dir(tmp_path, rollout_factory):
    rollout_factory(tmp_path / "data", 4, task="pick")  # synthetic scenes, labelled pick
    run_dir = train_module.main(
        ["--task", "pick", "--data", str(tmp_path / "data"), "--num_components", "1",
         "--output_dir", str(tmp_path / "runs"), "--debug", "--no_progress"]
    )  # fmt: skip
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert metrics["epochs_done"] == 2
    assert set(metrics["train_rollouts"]).isdisjoint(metrics["val_rollouts"])
    assert all(math.isfinite(h["val_nll"]) for h in metrics["history"])
    config = json.loads((run_dir / "config.json").read_text())
    machine = config.pop("machine")
    assert machine["precision"] == ("bf16" if native_bf16() else "fp32")
    assert machine["torch_cpu_capability"] and machine["cpu_model"]
    assert json.loads(json.dumps(train_module.RunConfig.from_dict(config).to_dict())) == config
    best = load_checkpoint(run_dir / "checkpoint_best.pt")
    assert best.extra["task"] == "pick"
    assert best.extra["val_nll"] == pytest.approx(metrics["best_val_nll"])
    assert config["max_minutes"] == 15.0  # the default budget
    # The view cache sits beside the run directories: 4 rollouts' selections and view indices.
    cache = tmp_path / "runs" / "viewpoint_cache"
    assert len(list(cache.glob("*.npz"))) == len(list(cache.glob("*.indices.npy"))) == 4
    # A resume may give the run a new total budget (one its budget stopped continues).
    assert train_module.main(["--resume", str(run_dir), "--max_minutes", "40", "--no_progress"])
    assert json.loads((run_dir / "config.json").read_text())["max_minutes"] == 40.0
    copy = tmp_path / "shipped" / "pick.pt"
    # keeps the run's own budget; --cache_dir puts the cache elsewhere (a study shares one)
    shared = tmp_path / "shared_cache"
    train_module.main(
        ["--resume", str(run_dir), "--no_progress", "--copy_to", str(copy),
         "--cache_dir", str(shared)]
    )  # fmt: skip
    assert len(list(shared.glob("*.indices.npy"))) == 4
    assert json.loads((run_dir / "config.json").read_text())["max_minutes"] == 40.0
    # The copy names the command that made the run, and every one that resumed it.
    shipped = json.loads(copy.with_suffix(".metrics.json").read_text())
    assert shipped["command"].startswith("python -m n2m_drake.n2m.train --task pick --data")
    assert len(shipped["commands"]) == 3 and "--copy_to" in shipped["commands"][2]
    assert [c.split()[3] for c in shipped["commands"]] == ["--task", "--resume", "--resume"]


def test_task_must_match_the_data(tmp_path, rollout_factory):
    rollout_factory(tmp_path / "data", 3)
    with pytest.raises(ValueError, match="task 'synthetic', not 'pick'"):
        train_module.train(small_config(tmp_path / "data", task="pick"), tmp_path / "r" / "d" / "x")


def test_no_successes_is_a_clear_error(tmp_path, rollout_factory):
    rollout_factory(tmp_path / "data", 2, fail_every=1)
    with pytest.raises(ValueError, match="no training items"):
        train_module.train(small_config(tmp_path / "data"), tmp_path / "r" / "d" / "x")


def test_resume_gives_the_uninterrupted_weights(tmp_path, rollout_factory):
    rollout_factory(tmp_path / "data", 4)
    config = small_config(tmp_path / "data")
    full, part = tmp_path / "o" / "d" / "full", tmp_path / "o" / "d" / "part"
    for d in (full, part):
        d.mkdir(parents=True)
    train_module.train(config, full, progress=False)
    train_module.train(config, part, progress=False, stop_after_epochs=1)
    assert json.loads((part / "metrics.json").read_text())["epochs_done"] == 1
    train_module.train(config, part, progress=False, resume=True)
    a = load_checkpoint(full / "checkpoint_last.pt")
    b = load_checkpoint(part / "checkpoint_last.pt")
    for k, v in a.model.state_dict().items():
        torch.testing.assert_close(b.model.state_dict()[k], v, rtol=0, atol=0)
    history_a = json.loads((full / "metrics.json").read_text())["history"]
    history_b = json.loads((part / "metrics.json").read_text())["history"]
    assert [h["val_nll"] for h in history_a] == [h["val_nll"] for h in history_b]


def test_training_lowers_the_validation_nll(tmp_path, rollout_factory):
    rollout_factory(tmp_path / "data", 5)
    config = small_config(tmp_path / "data", epochs=8, max_items_per_epoch=32)
    run = tmp_path / "o" / "d" / "r"
    run.mkdir(parents=True)
    metrics = train_module.train(config, run, progress=False)
    nll = [h["val_nll"] for h in metrics["history"]]
    assert nll[-1] < nll[0] - 1.0


def test_validation_subset_is_capped_and_depends_on_the_split_only(tmp_path, rollout_factory):
    from n2m_drake.n2m.data.dataset import N2MDataset

    rollout_factory(tmp_path / "data", 3)
    val = N2MDataset(tmp_path / "data", split="all", config=small_config("").augment)
    assert train_module.validation_items(val, None, 0) is val
    assert train_module.validation_items(val, len(val), 0) is val
    a = train_module.validation_items(val, 3, split_seed=0)
    assert len(a) == 3 and list(a.indices) == sorted(a.indices)
    assert list(train_module.validation_items(val, 3, split_seed=0).indices) == list(a.indices)
    others = [list(train_module.validation_items(val, 3, s).indices) for s in range(1, 6)]
    assert any(o != list(a.indices) for o in others)
    # In a run, the capped set is what is validated.
    run = tmp_path / "o" / "d" / "r"
    run.mkdir(parents=True)
    history = train_module.train(
        small_config(tmp_path / "data", epochs=1, max_val_items=1), run, progress=False
    )["history"]
    assert history[0]["val_items"] == 1


def test_chamfer_distance():
    rng = np.random.default_rng(0)
    a = torch.from_numpy(rng.normal(size=(2, 16, 3)))
    assert float(pretrain_module.chamfer_l2(a, a[:, torch.randperm(16)])) == pytest.approx(0.0)
    b = a + torch.tensor([0.1, 0.0, 0.0], dtype=a.dtype)
    assert float(pretrain_module.chamfer_l2(a, b)) == pytest.approx(
        float(pretrain_module.chamfer_l2(b, a))
    )
    assert float(pretrain_module.chamfer_l2(a, b)) > 0


def test_pretraining_lowers_reconstruction_and_feeds_training(
    tmp_path, rollout_factory, monkeypatch
):
    # Pretraining learns from the failed rollouts' scenes (the default), training from the rest.
    rollout_factory(tmp_path / "data", 6, fail_every=2)
    encoder = encoder_config("point_bert", num_groups=16, group_size=16, dim=32, depth=1,
                             num_heads=2, tokenizer_dims=(16, 32, 32))  # fmt: skip
    run = tmp_path / "pre"
    run.mkdir()
    metrics = pretrain_module.pretrain(
        [str(tmp_path / "data")],
        run,
        encoder_cfg=encoder,
        augment=AugmentConfig(num_viewpoints=12, num_points=1024),
        optim=TrainConfig(lr=3e-3, warmup_steps=2),
        epochs=6,
        batch_size=4,
        max_items_per_epoch=16,
        max_minutes=None,
        num_workers=0,
        progress=False,
    )
    chamfer = [h["chamfer"] for h in metrics["history"]]
    assert chamfer[-1] < 0.8 * chamfer[0]
    state, loaded_cfg = pretrain_module.load_pretrained(run / "encoder.pt")
    assert loaded_cfg == encoder
    model_cfg = ModelConfig(encoder=encoder, head=GMMHeadConfig(hidden_dims=(32,)))
    config = small_config(tmp_path / "data", model=model_cfg, epochs=1,
                          pretrained=str(run / "encoder.pt"))  # fmt: skip
    out = tmp_path / "o" / "d" / "r"
    out.mkdir(parents=True)
    seen = {}
    original = train_module.load_pretrained_encoder

    def spy(model, path):
        original(model, path)
        seen.update({k: v.clone() for k, v in model.encoder.state_dict().items()})

    monkeypatch.setattr(train_module, "load_pretrained_encoder", spy)
    train_module.train(config, out, progress=False, stop_after_epochs=1)
    monkeypatch.undo()
    for k, v in state.items():
        torch.testing.assert_close(seen[k], v)
    # No weight depends on the number of tokens: other FPS centre counts load the same weights.
    more_tokens = dataclasses.replace(
        model_cfg, encoder=dataclasses.replace(encoder, num_groups=24)
    )
    model = build_model(more_tokens)
    train_module.load_pretrained_encoder(model, str(run / "encoder.pt"))
    for k, v in state.items():
        torch.testing.assert_close(model.encoder.state_dict()[k], v)
    other = dataclasses.replace(encoder, group_size=8)  # still the same weights' shapes: refused
    with pytest.raises(ValueError, match="pretrained encoder config"):
        train_module.load_pretrained_encoder(
            build_model(dataclasses.replace(model_cfg, encoder=other)), str(run / "encoder.pt")
        )
    bad = small_config(tmp_path / "data", pretrained=str(run / "encoder.pt"))  # pointnet model
    with pytest.raises(ValueError, match="pretrained encoder config"):
        train_module.train(bad, out, progress=False)


def test_copy_to_ships_the_checkpoint_with_its_split(tmp_path, rollout_factory):
    rollout_factory(tmp_path / "data", 5, task="pick")
    ship = tmp_path / "ship" / "pick.pt"
    train_module.main(
        ["--task", "pick", "--data", str(tmp_path / "data"), "--num_components", "1",
         "--output_dir", str(tmp_path / "runs"), "--debug", "--no_progress",
         "--copy_to", str(ship)]
    )  # fmt: skip
    assert ship.is_file()
    split = json.loads(ship.with_suffix(".metrics.json").read_text())
    # The held-out split n2m.evaluate reads (tests/n2m/test_n2m_evaluate_real.py).
    assert split["val_rollouts"] and set(split["val_rollouts"]).isdisjoint(split["train_rollouts"])
    assert "n2m.train" in split["command"]
    config = json.loads(ship.with_suffix(".config.json").read_text())
    assert config["task"] == "pick" and "machine" in config


def test_views_per_rollout_pairs_every_batch(tmp_path, rollout_factory, monkeypatch):
    rollout_factory(tmp_path / "data", 5)
    seen = []
    original = train_module.to_batch

    def recording(collated):
        batch = original(collated)
        seen.append(batch.rollouts.tolist())
        return batch

    monkeypatch.setattr(train_module, "to_batch", recording)
    config = small_config(tmp_path / "data", epochs=1, views_per_rollout=2)
    run = tmp_path / "o" / "d" / "r"
    run.mkdir(parents=True)
    train_module.train(config, run, progress=False)
    assert seen and all(len(ids) == 4 for ids in seen)
    assert all(ids[0] == ids[1] and ids[2] == ids[3] for ids in seen)
    with pytest.raises(SystemExit):  # a pair would straddle two batches
        train_module.parse_args(
            ["--task", "pick", "--data", "d", "--batch_size", "5", "--views_per_rollout", "2"]
        )


def test_a_run_stored_before_new_fields_existed_resumes(tmp_path, rollout_factory):
    rollout_factory(tmp_path / "data", 4, task="pick")
    run_dir = train_module.main(
        ["--task", "pick", "--data", str(tmp_path / "data"), "--num_components", "1",
         "--output_dir", str(tmp_path / "runs"), "--debug", "--no_progress"]
    )  # fmt: skip
    config = json.loads((run_dir / "config.json").read_text())
    for name in ("views_per_rollout", "max_scenes", "steps"):  # as a run stored by older code
        del config[name]
    (run_dir / "config.json").write_text(json.dumps(config))
    (run_dir / "commands.json").unlink()  # older runs did not record their commands
    copy = tmp_path / "copy.pt"
    resume = ["--resume", str(run_dir), "--no_progress", "--copy_to", str(copy)]
    assert train_module.main(resume) == run_dir
    commands = json.loads(copy.with_suffix(".metrics.json").read_text())["commands"]
    assert commands[0].startswith("(the command that made this run was not recorded)")
    assert commands[1].startswith("python -m n2m_drake.n2m.train --resume")


def test_a_step_budget_plans_the_epochs_that_reach_it(tmp_path, rollout_factory):
    """--steps: 16 items of batch 4 make 4 steps an epoch, so 9 steps plan 3 whole epochs
    (and `epochs` is ignored); the run stops there."""
    rollout_factory(tmp_path / "data", 4)
    run = tmp_path / "o" / "d" / "steps"
    run.mkdir(parents=True)
    metrics = train_module.train(
        small_config(tmp_path / "data", epochs=50, steps=9), run, progress=False
    )
    assert (metrics["planned_epochs"], metrics["epochs_done"]) == (3, 3)
    assert metrics["requested_epochs"] == 3
    args = train_module.parse_args(["--task", "pick", "--data", "d", "--steps", "700"])
    assert train_module.config_from_args(args).steps == 700


def test_a_run_its_time_budget_cuts_records_the_epochs_it_asked_for(tmp_path, rollout_factory):
    """A budget smaller than one epoch shortens the plan to 1 epoch after the first: the
    metrics keep the 3 asked for, so a study can tell the run was cut (load-dependent)."""
    rollout_factory(tmp_path / "data", 4)
    run = tmp_path / "o" / "d" / "cut"
    run.mkdir(parents=True)
    metrics = train_module.train(
        small_config(tmp_path / "data", epochs=3, max_minutes=1e-6), run, progress=False
    )
    assert (metrics["epochs_done"], metrics["planned_epochs"]) == (1, 1)
    assert metrics["requested_epochs"] == 3


def test_num_points_and_num_groups_reach_the_config():
    base = ["--task", "pick", "--data", "d"]
    points = train_module.config_from_args(train_module.parse_args([*base, "--num_points", "2048"]))
    assert points.augment.num_points == 2048  # inference reads it back (for_checkpoint)
    config = train_module.config_from_args(train_module.parse_args([*base, "--num_groups", "128"]))
    assert config.model.encoder.num_groups == 128
    assert (
        train_module.config_from_args(train_module.parse_args(base)).model.encoder.num_groups == 64
    )
    args = train_module.parse_args([*base, "--encoder", "pointnet", "--num_groups", "128"])
    with pytest.raises(UserError, match="--num_groups applies to point_bert"):
        train_module.config_from_args(args)
