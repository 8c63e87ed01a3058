"""Trial runner: serial and parallel runs give identical per-trial outcomes."""

from n2m_drake.cli import UserError
from n2m_drake.policies.evaluate import make_trials, resolve_policy
from n2m_drake.policies.trials import PolicySpec, run_trials, wilson_interval


def _strip(outcome):
    """The outcome without its wall-clock timings (they differ from run to run)."""
    return {k: v for k, v in outcome.to_dict().items() if not k.endswith("wall_time_s")}


def test_serial_and_parallel_agree():
    trials = make_trials("pick", "region:collection", 2, seed=4)
    spec = PolicySpec("expert")
    serial, parallel = {}, {}
    run_trials(trials, spec, lambda t, o: serial.update({t.index: _strip(o)}), workers=0)
    run_trials(trials, spec, lambda t, o: parallel.update({t.index: _strip(o)}), workers=2)
    assert serial == parallel
    # Region draws differ between trials but are fixed by the seed.
    starts = [serial[i]["X_WB_start"] for i in sorted(serial)]
    assert starts[0] != starts[1]


def test_wilson_interval():
    lo, hi = wilson_interval(50, 50)
    assert hi == 1.0 and 0.9 < lo < 0.95
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and 0.25 < hi < 0.35


def test_missing_checkpoint_is_a_clear_error(tmp_path):
    import pytest

    with pytest.raises(UserError, match="no policy checkpoint"):
        resolve_policy("pick", str(tmp_path / "nope.pt"))
    with pytest.raises(UserError, match="region"):
        make_trials("pick", "region:moon", 1, 0)


def test_success_map_cells_keep_reference_modes_apart(tmp_path):
    from n2m_drake.policies.success_map import cell_rates, plot_maps

    trials = [
        {"offset": [0.1, 0.0, 0.0], "reference": 0, "success": True},
        {"offset": [0.1, 0.0, 0.0], "reference": 1, "success": False},
        {"offset": [0.1, 0.0, 0.0], "reference": 1, "success": True},
        {"offset": [0.0, -0.1, 0.0], "success": False},  # records without a reference: mode 0
    ]
    cells = cell_rates({"trials": trials})
    assert cells == {(0, 0.1, 0.0): [1, 1], (1, 0.1, 0.0): [1, 2], (0, 0.0, -0.1): [0, 1]}
    plot_maps({"cnn": cells}, 0.1, 0.1, "modes", tmp_path / "map")
    assert (tmp_path / "map.png").read_bytes().startswith(b"\x89PNG")
    assert "<svg" in (tmp_path / "map.svg").read_text()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["map.png", "map.svg"]  # no temp left
