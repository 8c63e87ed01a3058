"""Every CLI fails like a well-made tool (issue #13): a user's mistake is one line on stderr
and exit 2, a count or step that makes no sense is refused by the parser, output paths and
checkpoints are checked before any work. One test per row of the issue's table; the signal
rows (real worker processes) are in test_cli_signals.py."""

import json
import logging
import re

import pytest

from n2m_drake import bench, simulate
from n2m_drake.cli import UserError, run_main
from n2m_drake.experiments import report, reposition
from n2m_drake.n2m import evaluate as n2m_evaluate
from n2m_drake.n2m import pretrain
from n2m_drake.n2m import train as n2m_train
from n2m_drake.n2m.data import collect
from n2m_drake.paths import ARTIFACTS_DIR, DIAGRAMS_DIR
from n2m_drake.policies import collect_demos, evaluate, success_map
from n2m_drake.policies import train as policies_train
from n2m_drake.policies import trials as trials_module

DROP = str(DIAGRAMS_DIR / "drop.yaml")


def one_line_error(main, argv, capsys, *fragments) -> str:
    """Runs ``main`` like ``python -m``; asserts exit 2 and a single stderr line holding
    every fragment (and no traceback); returns the line."""
    code = run_main(main, [str(a) for a in argv])
    lines = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert code == 2, lines
    assert len(lines) == 1, lines
    assert lines[0].startswith(f"python -m {main.__module__}: error: ")
    for fragment in fragments:
        assert fragment in lines[0], lines[0]
    return lines[0]


def parser_rejects(main, argv, capsys, option: str) -> None:
    with pytest.raises(SystemExit) as info:
        main([str(a) for a in argv])
    err = capsys.readouterr().err
    assert info.value.code == 2 and f"argument {option}" in err, err
    assert "Traceback" not in err


@pytest.fixture
def bad_checkpoints(tmp_path, tiny_n2m_checkpoint):
    """Files a user may hand over by mistake, by name: truncated, garbage, wrong kind."""
    shipped = (ARTIFACTS_DIR / "policies" / "drop" / "cnn.pt").read_bytes()
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(shipped[: len(shipped) // 3])
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a checkpoint\n" * 64)
    return {"truncated": truncated, "garbage": garbage, "n2m": tiny_n2m_checkpoint}


# -- scenarios ------------------------------------------------------------------------------


def test_malformed_yaml_in_scenario_text_or_file_is_one_line(tmp_path, capsys):
    one_line_error(
        simulate.main,
        ["--scenario_file", DROP, "--scenario_text", "{seed: [1, 2"],
        capsys,
        "--scenario_text: not valid YAML at line 1, column 13",
    )
    bad = tmp_path / "bad.yaml"
    bad.write_text("task: drop\nseed: [1,\nrobot: {\n")
    one_line_error(
        simulate.main, ["--scenario_file", bad], capsys, f"scenario file {bad}", "line 4"
    )


@pytest.mark.parametrize(
    "text, message",
    [
        ("{predictr: {}}", "unknown field 'predictr'"),
        ("{seed: three}", "field 'seed' must be of type int"),
        ("{robot: {base: {start_pose: [0, 0]}}}", "robot.base.start_pose"),
    ],
)
def test_unknown_key_and_wrong_type_name_the_field_alone(text, message, capsys):
    one_line_error(
        simulate.main, ["--scenario_file", DROP, "--scenario_text", text], capsys, message
    )


def test_missing_scenario_file_is_one_line(tmp_path, capsys):
    one_line_error(
        simulate.main,
        ["--scenario_file", tmp_path / "nope.yaml"],
        capsys,
        "nope.yaml does not exist",
    )


def test_negative_duration_is_refused_by_the_parser(capsys):
    parser_rejects(
        simulate.main, ["--scenario_file", DROP, "--duration", "-1"], capsys, "--duration"
    )


def test_mobipi_without_demos_says_what_to_pass(capsys):
    one_line_error(
        simulate.main,
        ["--scenario_file", DROP, "--scenario_text", "{predictor: !MobiPi {}}"],
        capsys,
        "predictor.demos",
        "!MobiPi {demos: outputs/demos/pick}",
    )


# -- checkpoints ----------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["truncated", "garbage"])
def test_bad_n2m_checkpoint_is_one_line_naming_the_file(kind, bad_checkpoints, tmp_path, capsys):
    path = bad_checkpoints[kind]
    one_line_error(
        n2m_evaluate.main,
        ["--checkpoint", path, "--data", tmp_path, "--output", tmp_path / "eval.json"],
        capsys,
        f"{path} is not a readable checkpoint",
    )


@pytest.mark.parametrize("kind", ["truncated", "garbage", "n2m"])
@pytest.mark.parametrize("tool", ["evaluate", "collect"])
def test_bad_policy_checkpoint_is_refused_before_any_worker(
    tool, kind, bad_checkpoints, tmp_path, monkeypatch, capsys
):
    def no_worker(*args, **kwargs):
        raise AssertionError("a worker pool was started")

    monkeypatch.setattr(trials_module, "run_pool", no_worker)
    monkeypatch.setattr(collect, "run_pool", no_worker)
    path, out = bad_checkpoints[kind], tmp_path / "out"
    if tool == "evaluate":
        main, argv = evaluate.main, ["--task", "drop", "--trials", "2", "--output_dir", out]
    else:
        main, argv = collect.main, ["--task", "drop", "--successes", "2", "--output_dir", out]
    expected = "not an n2m_drake policy checkpoint" if kind == "n2m" else "corrupt or truncated"
    one_line_error(main, [*argv, "--policy", path, "--workers", "2"], capsys, str(path), expected)
    assert not out.exists()  # collect used to leave an empty folder behind


# -- counts, steps, choices -----------------------------------------------------------------


@pytest.mark.parametrize(
    "main, argv, option",
    [
        (evaluate.main, ["--task", "drop", "--trials", "0"], "--trials"),
        (evaluate.main, ["--task", "drop", "--trials", "-2"], "--trials"),
        (collect.main, ["--task", "drop", "--output_dir", "x", "--successes", "0"], "--successes"),
        (collect.main, ["--task", "drop", "--output_dir", "x", "--successes", "-1"], "--successes"),
        (collect_demos.main, ["--task", "drop", "--output_dir", "x", "--num", "-3"], "--num"),
        (success_map.main, ["--task", "drop", "--output", "x", "--trials", "0"], "--trials"),
        (success_map.main, ["--task", "drop", "--output", "x", "--step_m", "0"], "--step_m"),
        (n2m_train.main, ["--task", "juggle", "--data", "x"], "--task"),
        (reposition.main, ["--task", "juggle", "--output", "x.json"], "--task"),
    ],
)
def test_parser_refuses_counts_steps_and_tasks_that_make_no_sense(main, argv, option, capsys):
    parser_rejects(main, argv, capsys, option)


# -- output paths ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    "main, argv",
    [
        (simulate.main, ["--scenario_file", DROP]),
        (evaluate.main, ["--task", "drop", "--policy", "expert"]),
        (collect.main, ["--task", "drop", "--successes", "1"]),
        (collect_demos.main, ["--task", "drop", "--num", "1"]),
        (policies_train.main, ["--task", "drop", "--demos", "demos"]),
        (n2m_train.main, ["--task", "drop", "--data", "rollouts"]),
        (pretrain.main, ["--data", "rollouts"]),
    ],
)
@pytest.mark.parametrize("nested", [False, True])
def test_output_folder_that_is_a_file_is_one_line(main, argv, nested, tmp_path, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    out = blocker / "sub" if nested else blocker
    one_line_error(main, [*argv, "--output_dir", out], capsys, f"{blocker} is a file, not a folder")


def test_reposition_output_folder_is_refused_before_the_first_trial(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(reposition, "run", lambda *a, **k: pytest.fail("trials ran"))
    one_line_error(reposition.main, ["--task", "drop", "--output", tmp_path], capsys, "is a folder")


@pytest.mark.parametrize("text", ['{"head": flatten}', "[1, 2]", '{"no_such_field": 1}'])
def test_policy_text_that_is_no_json_object_is_one_line(text, tmp_path, capsys):
    demos = tmp_path / "demos"
    demos.mkdir()
    (demos / "manifest.json").write_text(json.dumps({"format_version": 1, "episodes": []}))
    argv = ["--task", "drop", "--demos", demos, "--output_dir", tmp_path / "runs"]
    one_line_error(policies_train.main, [*argv, "--policy_text", text], capsys, "--policy_text")
    assert not (tmp_path / "runs").exists()


def test_bench_output_that_is_an_empty_file_is_new(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(bench.SECTIONS, "sim", lambda: {"realtime_rate": 1.0})
    output = tmp_path / "bench.json"
    output.write_text("")
    assert run_main(bench.main, ["--only", "sim", "--output", str(output)]) == 0
    results = json.loads(output.read_text())
    assert results["sim"]["realtime_rate"] == 1.0 and "machine" in results
    output.write_text("{not json")
    one_line_error(bench.main, ["--only", "sim", "--output", output], capsys, "not valid JSON")
    assert output.read_text() == "{not json"  # left for the user to fix


def test_n2m_evaluate_without_held_out_rollouts_names_rollouts_all(
    tmp_path, tiny_n2m_checkpoint, rollout_factory, capsys
):
    data = tmp_path / "rollouts"
    rollout_factory(data, 3)
    checkpoint = tiny_n2m_checkpoint
    argv = ["--checkpoint", checkpoint, "--data", data, "--output", tmp_path / "e.json"]
    one_line_error(n2m_evaluate.main, argv, capsys, "split) is missing", "--rollouts all")
    # Every rollout was trained on: the validation split names none of them.
    checkpoint.with_suffix(".metrics.json").write_text(json.dumps({"val_rollouts": [99]}))
    one_line_error(n2m_evaluate.main, argv, capsys, "no held-out", "--rollouts all")


# -- help and logs --------------------------------------------------------------------------


def help_text(main, capsys) -> str:
    with pytest.raises(SystemExit):
        main(["--help"])
    return capsys.readouterr().out


@pytest.mark.parametrize("main", [collect.main, collect_demos.main])
def test_help_examples_write_into_outputs(main, capsys):
    text = help_text(main, capsys)
    assert "--output_dir outputs/" in text and "--output_dir artifacts" not in text


@pytest.mark.parametrize("main", [n2m_train.main, policies_train.main])
def test_help_shows_each_default_once(main, capsys):
    text = help_text(main, capsys)
    assert "(default: None)" not in text
    for option in re.split(r"\n  (?=-)", text):
        assert option.count("default") <= 1, option
    if main is n2m_train.main:
        assert "random training items per epoch (default: all)" in " ".join(text.split())


def test_report_help_names_all_its_sources(capsys):
    text = help_text(report.main, capsys)
    for source in (
        "artifacts/bench.json",
        "artifacts/policies/<task>/<policy>_eval_reference.json",
        "artifacts/success_maps/<task>.json",
        "artifacts/checkpoints/<task>.pt",
        "artifacts/checkpoints/ablation/",
        "artifacts/reposition/<task>.json",
    ):
        assert source in text, source


def test_simulate_records_without_announcing_a_meshcat_server(caplog):
    from pydrake.geometry import Meshcat

    with caplog.at_level(logging.INFO, logger="drake"):
        Meshcat()
        assert "listening" in caplog.text  # what a plain Meshcat logs
        caplog.clear()
        simulate.recording_meshcat()
        assert "listening" not in caplog.text


# -- the error path itself ------------------------------------------------------------------


def test_a_bug_keeps_its_traceback_and_ctrl_c_is_one_line(capsys):
    def buggy(argv):
        raise KeyError("a bug")

    with pytest.raises(KeyError):
        run_main(buggy, [])

    def interrupted(argv):
        raise KeyboardInterrupt

    assert run_main(interrupted, []) == 130
    assert capsys.readouterr().err.count("\n") == 1

    def user_mistake(argv):
        raise UserError("two\nlines")

    assert run_main(user_mistake, []) == 2
    assert capsys.readouterr().err.strip().endswith("error: two; lines")


def test_cli_types():
    import argparse

    from n2m_drake.cli import nonneg_float, positive_float, positive_int

    assert positive_int("3") == 3 and positive_float("0.5") == 0.5 and nonneg_float("0") == 0.0
    for parse, text in [(positive_int, "0"), (positive_int, "1.5"), (positive_float, "nan"),
                        (positive_float, "-1"), (nonneg_float, "-0.1")]:  # fmt: skip
        with pytest.raises(argparse.ArgumentTypeError):
            parse(text)
