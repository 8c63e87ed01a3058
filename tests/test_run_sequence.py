"""run_sequence end to end on a tiny budget: one pick_drop trial writes a valid run directory."""

import json

from n2m_drake import run_sequence

STAGE_KEYS = {"stage", "predictor", "outcome", "failed_in", "reason", "times_s", "wall_s",
              "navigation_pose", "predicted_pose", "plans", "base_motion_contacts"}  # fmt: skip


def test_pick_drop_trial_writes_metrics_and_sankey(tmp_path):
    # Stay: no repositioning; the pick policy gets 0.5 s (a debug budget), so the trial is short
    # whatever the policy does.
    argv = ["--task", "pick_drop", "--seed", "1", "--trials", "1", "--predictor", "!Stay {}",
            "--scenario_text", "{sequence: {manipulate_timeout_s: 0.5}}",
            "--output_dir", str(tmp_path), "--copy_to", str(tmp_path / "copy")]  # fmt: skip
    assert run_sequence.main(argv) == 0
    (run_dir,) = tmp_path.glob("*/*_pick_drop_Stay_s1")
    assert (run_dir / "scenario.yaml").is_file() and (run_dir / "sankey.png").stat().st_size
    metrics = json.loads((run_dir / "metrics.json").read_text())
    (trial,) = metrics["trials"]
    assert trial["seed"] == 1 and [r["stage"] for r in trial["stages"]] == ["pick", "drop"]
    pick, drop = trial["stages"]
    assert STAGE_KEYS <= set(pick)
    # The base navigated (a plan, a pose in the task area) without touching the scene.
    assert pick["plans"][0]["success"] and pick["navigation_pose"] is not None
    assert pick["base_motion_checks"] > 0 and pick["base_motion_contacts"] == 0
    assert pick["times_s"]["navigate"] > 0
    if pick["outcome"] == "failed":
        assert pick["failed_in"] == "manipulate" and pick["reason"]
        assert drop["outcome"] == "not_reached" and not trial["success"]
    summary = metrics["summary"]
    assert summary["trials"] == 1 and summary["stages"][0]["reached"] == 1
    # Stay predicts where the base stands: its distance to the reference is recorded.
    assert pick["reference_dist_m"] > 0 and summary["stages"][0]["predicted"] == 1
    assert summary["command"].endswith(
        "--predictor '!Stay {}' --scenario_text "
        "'{sequence: {manipulate_timeout_s: 0.5}}' "
        f"--output_dir {tmp_path} --copy_to {tmp_path / 'copy'}"
    )
    for name in ("scenario.yaml", "metrics.json", "sankey.png"):
        assert (tmp_path / "copy" / name).read_bytes() == (run_dir / name).read_bytes()
