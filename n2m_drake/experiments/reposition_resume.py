"""Resuming a reposition run: which finished results of an output file still hold.

A run's results are a table: one row per trial (a seeded scene and navigation pose), one
column per predictor (its pose and the policy's rollout from it). The scene parameters
(`SCENE_KEYS`: task, policy, seed, layout, scene group, the navigation-pose rule) fix every
row; each predictor's column further depends on its own parameters (`PREDICTOR_KEYS`: N2M's
checkpoint and inference version, Mobi-π's demonstrations), and on nothing else. So a rerun

- with other scene parameters is refused (its rows would be other scenes);
- with a predictor whose own parameters changed (a retrained checkpoint at the same path)
  keeps every other column and runs that one again, in every trial;
- asking for predictors the file lacks adds their columns to the finished trials;
- asking for fewer predictors keeps the columns it did not ask for (nothing is dropped);
- runs again any column recorded as a trial error (a worker killed, a lost node).
"""

from __future__ import annotations

from n2m_drake.cli import UserError

SCENE_KEYS = ("task", "policy", "policy_sha256", "seed", "layout", "scenes", "navigation")
PREDICTOR_KEYS = {
    "n2m": ("checkpoint", "checkpoint_sha256", "n2m_inference"),
    "mobipi": ("mobipi_demos", "mobipi_demos_sha256"),
}


def predictor_params(params: dict, name: str) -> dict:
    """The parameters of `params` (a run's flat parameter dict) that predictor `name`'s
    column depends on."""
    return {key: params.get(key) for key in PREDICTOR_KEYS.get(name, ())}


def merge_previous(
    previous: dict, params: dict, requested: list[str], source: str
) -> tuple[dict[int, dict], list[str], dict, list[str]]:
    """Resumes from `previous` (an output file's contents) for a run of `params` asking for
    the `requested` predictors. Returns (rows by trial index with only the columns that
    still hold, the predictors of the merged run, its parameters, one note per predictor
    column that is run again). Raises UserError when the scene parameters differ."""
    old = previous.get("params") or {}
    scene = {k: params.get(k) for k in SCENE_KEYS}
    old_scene = {k: old.get(k) for k in SCENE_KEYS}
    if scene != old_scene:
        raise UserError(
            f"{source} holds trials of {old_scene}, not {scene} (other scenes or another "
            "policy); to resume use the same parameters (predictors may be added), or "
            "another --output"
        )
    old_predictors = list(old.get("predictors", []))
    stale = {
        name
        for name in requested
        if name in old_predictors and predictor_params(old, name) != predictor_params(params, name)
    }
    predictors = old_predictors + [p for p in requested if p not in old_predictors]
    merged = dict(params, predictors=predictors)
    for name in old_predictors:  # kept columns keep the parameters they were run with
        if name not in requested:
            merged.update(predictor_params(old, name))
    notes = [
        f"{name}: its parameters changed ({predictor_params(old, name)} → "
        f"{predictor_params(params, name)}); its column is run again"
        for name in sorted(stale)
    ]
    rows = {}
    for row in previous.get("trials", []):
        kept = {k: v for k, v in row.items() if k not in stale}
        for name in predictors:
            if isinstance(kept.get(name), dict) and kept[name].get("reason") == "trial_error":
                del kept[name]
        rows[int(row["trial"])] = kept
    return rows, predictors, merged, notes


def missing_columns(row: dict | None, requested: list[str]) -> tuple[str, ...]:
    """The requested predictors that a trial's row (None: not run) still needs."""
    if row is None:
        return tuple(requested)
    return tuple(name for name in requested if name not in row)
