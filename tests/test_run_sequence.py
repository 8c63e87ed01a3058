"""run_sequence (the demo job): the scenario's predictor repositions the base at the pick stage."""

import json

import numpy as np

from n2m_drake import run_sequence


def test_run_sequence_repositions_with_the_scenario_predictor(tmp_path):
    # The Oracle (ground truth) makes the expected pose known: the pick reference pose.
    argv = ["--task", "pick_drop", "--seed", "2", "--duration", "4", "--output_dir",
            str(tmp_path), "--scenario_text", "{predictor: !Oracle {}}"]  # fmt: skip
    assert run_sequence.main(argv) == 0
    (run_dir,) = tmp_path.glob("*/*_pick_drop_sequence_s2")
    m = json.loads((run_dir / "metrics.json").read_text())
    assert m["stage"] == "pick" and m["predictor"] == "Oracle" and m["collision_free"]
    assert m["predicted_to_reference_m"] < 1e-9
    nav, pose = np.array(m["navigation_pose"]), np.array(m["predicted_pose"])
    assert np.linalg.norm(nav[:2] - pose[:2]) > 0.05  # it did move
    assert m["base_error_m"] < 0.02  # and the base got there
    assert (run_dir / "cloud.npz").is_file() and (run_dir / "scenario.yaml").is_file()
