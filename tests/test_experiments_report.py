"""The README results block is rendered from the JSON artifacts alone."""

import json

from n2m_drake.experiments import report


def _write(path, data):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data))


def _ablation(root, name, pretrained, nll):
    base = root / "artifacts" / "checkpoints" / "ablation" / name
    base.parent.mkdir(parents=True, exist_ok=True)
    base.with_suffix(".pt").write_bytes(b"")
    _write(base.with_suffix(".config.json"), {"pretrained": pretrained})
    _write(base.with_suffix(".metrics.json"),
           {"epochs_done": 14, "train_seconds": 600.0, "command": f"train {name}"})  # fmt: skip
    summary = {"task": "pick", "data": "outputs/n2m_rollouts/pick", "nll_mean": nll,
               "n2m_dist_nearest_success_m_median": 0.05,
               "n2m_yaw_to_nearest_success_deg_median": 7.0,
               "n2m_dist_label_m_median": 0.19, "command": f"evaluate {name}"}  # fmt: skip
    _write(base.with_suffix(".eval.json"), {"summary": summary})


def test_pretraining_table_reads_the_shipped_pretraining_metrics(tmp_path):
    encoder = "outputs/n2m_pretrain/2026-01-01/run_a/encoder.pt"  # not shipped: outputs/
    _write(tmp_path / "artifacts/checkpoints/pretrained/run_a/metrics.json",
           {"history": [{"chamfer": 2.0}, {"chamfer": 1.5}], "items": 900,
            "items_per_epoch": 300, "outcome": "failure", "train_seconds": 120.0})  # fmt: skip
    _ablation(tmp_path, "pick_pretrained", encoder, -1.9)
    _ablation(tmp_path, "pick_scratch", None, -1.2)
    lines = report.pretraining_table(tmp_path)
    pretrained = next(line for line in lines if "Point-MAE" in line)
    assert "2 epochs, 300 random of 900 views of failure rollouts" in pretrained
    assert "Chamfer 2.00 → 1.50" in pretrained and "| -1.90 |" in pretrained
    scratch = next(line for line in lines if "| random |" in line)
    assert "| -1.20 |" in scratch and "`outputs/n2m_rollouts/pick`" in scratch
    assert "- `train pick_scratch`; `evaluate pick_scratch`" in lines


def test_check_mode_flags_an_out_of_date_readme(tmp_path, monkeypatch):
    readme = tmp_path / "README.md"
    readme.write_text(f"intro\n{report.BEGIN}\nstale\n{report.END}\nend\n")
    monkeypatch.setattr(report, "render", lambda: "fresh\n")
    try:
        report.main(["--readme", str(readme), "--check"])
    except SystemExit as e:
        assert "out of date" in str(e)
    else:
        raise AssertionError("--check accepted a stale README")
    assert report.main(["--readme", str(readme)]) == 0
    assert readme.read_text() == f"intro\n{report.BEGIN}\nfresh\n{report.END}\nend\n"
    assert report.main(["--readme", str(readme), "--check"]) == 0
