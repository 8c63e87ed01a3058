"""Seeded scene variation: where the scene's models stand (layout) and what colour they are
(appearance). Plain functions over Drake's model directives and SceneGraph roles, used by
`station.build_station`; unit-testable without a station.

Two independent seeds, so that one can change while the other stays (the paper's Q3: the
furniture's colours changed with the layout fixed, or the layout changed with the colours
fixed): ``Scenario.layout_seed`` (None: the scenario's seed) draws the pose perturbations
(`Scenario.randomization`), ``Scenario.appearance_seed`` (None: the models' own colours)
draws the colours of the models listed in ``Scenario.appearance``.
"""

from __future__ import annotations

import colorsys
import copy
import zlib
from dataclasses import dataclass

import numpy as np
from pydrake.geometry import IllustrationProperties, PerceptionProperties, Rgba, Role
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix

from n2m_drake.cli import UserError
from n2m_drake.scenario import AppearanceRandomization, PoseRandomization, Scenario

LAYOUT_STREAM = 1  # the stream the layout has always been drawn from (kept: same scenes)
APPEARANCE_STREAM = 29


def _perturb(X: RigidTransform, dx: float, dy: float, dyaw: float) -> RigidTransform:
    R = RotationMatrix.MakeZRotation(dyaw) @ X.rotation()
    return RigidTransform(R, X.translation() + np.array([dx, dy, 0.0]))


def _set_schema_transform(schema_transform, X: RigidTransform) -> None:
    schema_transform.translation = X.translation()
    schema_transform.set_rotation_rpy_deg(np.degrees(RollPitchYaw(X.rotation()).vector()))


def layout_rng(scenario: Scenario) -> np.random.Generator:
    """The generator of the scene's layout: ``layout_seed``, or the scenario's seed."""
    seed = scenario.seed if scenario.layout_seed is None else scenario.layout_seed
    return np.random.default_rng([seed, LAYOUT_STREAM])


def randomize_directives(directives, randomizations: list[PoseRandomization], rng):
    """Returns (perturbed copy of ``directives``, {model: [dx, dy, dyaw_rad]}).

    Each randomization perturbs the model's weld (``add_weld`` whose child is
    in the model) or its ``default_free_body_pose`` entries. The input list is
    never modified.
    """
    directives = [copy.deepcopy(d) for d in directives]
    offsets = {}
    for r in randomizations:
        dx = rng.uniform(*r.x_m)
        dy = rng.uniform(*r.y_m)
        dyaw = np.radians(rng.uniform(*r.yaw_deg))
        offsets[r.model] = [float(dx), float(dy), float(dyaw)]
        touched = False
        for d in directives:
            if d.add_weld and d.add_weld.child.split("::")[0] == r.model:
                X = d.add_weld.X_PC.GetDeterministicValue()
                _set_schema_transform(d.add_weld.X_PC, _perturb(X, dx, dy, dyaw))
                touched = True
            if d.add_model and d.add_model.name == r.model:
                for pose in d.add_model.default_free_body_pose.values():
                    _set_schema_transform(
                        pose, _perturb(pose.GetDeterministicValue(), dx, dy, dyaw)
                    )
                    touched = True
        if not touched:
            raise ValueError(
                f"randomization of {r.model!r}: the model has neither a weld nor a "
                "default_free_body_pose to perturb"
            )
    return directives, offsets


def draw_palette(
    spec: AppearanceRandomization, colours: list[tuple[float, float, float]], rng
) -> dict[tuple[float, float, float], tuple[float, float, float]]:
    """A new colour for each distinct colour of one model (parts that shared a colour keep
    sharing one): hue, saturation and value uniform in the spec's ranges (HSV, all in [0, 1])."""
    palette = {}
    for colour in colours:
        if colour in palette:
            continue
        h, s, v = (rng.uniform(*r) for r in (spec.hue, spec.saturation, spec.value))
        palette[colour] = tuple(float(c) for c in colorsys.hsv_to_rgb(h % 1.0, s, v))
    return palette


def _diffuse(properties) -> tuple[float, float, float] | None:
    if properties is None or not properties.HasProperty("phong", "diffuse"):
        return None
    rgba = properties.GetProperty("phong", "diffuse")
    return (round(rgba.r(), 4), round(rgba.g(), 4), round(rgba.b(), 4))


def apply_appearance(plant, scene_graph, scenario: Scenario) -> dict[str, dict]:
    """Recolours the visual geometries of the models in ``scenario.appearance`` (diffuse
    colour, for the cameras and the visualizer alike) from ``scenario.appearance_seed``; does
    nothing while that seed is None. Call after ``plant.Finalize()``, before a context exists.
    Returns {model: {old colour: new colour}} as hex strings (recorded with the station).

    Drake cannot replace perception properties in place (`RoleAssign.kReplace` refuses
    them), so the perception and illustration roles are removed and assigned anew with the
    colour changed (their other properties, the render label included, are kept)."""
    if scenario.appearance_seed is None or not scenario.appearance:
        return {}
    inspector = scene_graph.model_inspector()
    source = plant.get_source_id()
    applied = {}
    for spec in scenario.appearance:
        if not plant.HasModelInstanceNamed(spec.model):
            raise ValueError(f"appearance of {spec.model!r}: no such model in the scene")
        instance = plant.GetModelInstanceByName(spec.model)
        geometries = [
            g
            for i in plant.GetBodyIndices(instance)
            for g in plant.GetVisualGeometriesForBody(plant.get_body(i))
        ]
        colours = [_diffuse(inspector.GetPerceptionProperties(g)) for g in geometries]
        # Each model its own generator (keyed by its name): listing another model leaves the
        # colours of the others unchanged.
        rng = np.random.default_rng(
            [scenario.appearance_seed, APPEARANCE_STREAM, zlib.crc32(spec.model.encode())]
        )
        palette = draw_palette(spec, [c for c in colours if c is not None], rng)
        for g, old in zip(geometries, colours, strict=True):
            if old is None:
                continue
            rgba = Rgba(*palette[old], 1.0)
            perception = PerceptionProperties(inspector.GetPerceptionProperties(g))
            perception.UpdateProperty("phong", "diffuse", rgba)
            scene_graph.RemoveRole(source, g, Role.kPerception)
            scene_graph.AssignRole(source, g, perception)
            illustration = inspector.GetIllustrationProperties(g)
            if illustration is not None:  # the same way: a kReplace here warns, visualizer or not
                illustration = IllustrationProperties(illustration)
                illustration.UpdateProperty("phong", "diffuse", rgba)
                scene_graph.RemoveRole(source, g, Role.kIllustration)
                scene_graph.AssignRole(source, g, illustration)
        applied[spec.model] = {_hex(old): _hex(new) for old, new in palette.items()}
    return applied


def _hex(rgb) -> str:
    return "#" + "".join(f"{int(round(255 * c)):02x}" for c in rgb)


def add_vary_arguments(parser, between: str) -> None:
    """The ``--vary`` / ``--layout_seed`` flags of a CLI whose scenes form a `SceneGroup`
    (`between`: what the scenes are, for the help text)."""
    parser.add_argument(
        "--vary", default="layout", choices=VARY,
        help=f"what differs between {between}: the layout (default) or the furniture's "
        "colours in the layout of --layout_seed",
    )  # fmt: skip
    parser.add_argument("--layout_seed", type=int, help="the fixed layout of --vary appearance")


# What a scene group varies from scene to scene (the paper's Q3 groups): the layout (colours
# fixed: the models' own) or the appearance (layout fixed at a given layout seed).
VARY = ("layout", "appearance")


def trial_appearance(seed: int) -> str:
    """Scenario overrides that give a trial its own furniture colours, drawn from its seed (the
    layout stays the trial's own): demonstrations and policy evaluations in varied colours,
    for a policy that must find the task's objects whatever the furniture's colour."""
    return f"{{appearance_seed: {int(seed)}}}"


def scene_overrides(vary: str, scene: int | None, layout_seed: int | None = None) -> str | None:
    """Scenario overrides (YAML text for `Task.scenario`) of scene `scene` of a group that
    varies `vary`: ``layout`` — the layout of seed `scene` (None: the trial's own seed, no
    override), the models' own colours; ``appearance`` — the layout of `layout_seed`, the
    colours of seed `scene`."""
    if vary == "layout":
        if layout_seed is not None:
            raise ValueError("a group that varies the layout takes no fixed layout seed")
        return None if scene is None else f"{{layout_seed: {int(scene)}}}"
    if vary == "appearance":
        if layout_seed is None or scene is None:
            raise ValueError("a group that varies the appearance needs a layout seed and a scene")
        return f"{{layout_seed: {int(layout_seed)}, appearance_seed: {int(scene)}}}"
    raise ValueError(f"vary must be one of {VARY}, not {vary!r}")


@dataclass(frozen=True)
class SceneGroup:
    """Scenes that differ in `vary` only (`n2m_drake.scene.scene_overrides`).

    Attributes:
        vary: ``layout`` or ``appearance``.
        layout_seed: the fixed layout of an ``appearance`` group.
        count: scenes collected one after the other (None: every trial its own scene).
        per_scene: successful rollouts per scene (with `count`).
    """

    vary: str = "layout"
    layout_seed: int | None = None
    count: int | None = None
    per_scene: int | None = None

    def __post_init__(self):
        if self.vary not in VARY:
            raise UserError(f"--vary must be one of {VARY}, not {self.vary!r}")
        if (self.vary == "appearance") != (self.layout_seed is not None):
            raise UserError("--vary appearance needs --layout_seed (and only it takes one)")
        if (self.count is None) != (self.per_scene is None):
            raise UserError("a scene group needs both a scene count and successes per scene")

    def scene_of(
        self,
        successes_per_scene: dict[int, int],
        attempts_per_scene: dict[int, int] | None = None,
        max_attempts_per_scene: int | None = None,
    ) -> int | None:
        """The scene the next trial is for: the first that still lacks successes and has
        attempts left (None without scenes; `count` when none is left: every scene has its
        share or has spent its attempts, so one hard scene cannot starve the others)."""
        if self.count is None:
            return None
        attempts = attempts_per_scene or {}
        for k in range(self.count):
            spent = max_attempts_per_scene is not None and (
                attempts.get(k, 0) >= max_attempts_per_scene
            )
            if successes_per_scene.get(k, 0) < self.per_scene and not spent:
                return k
        return self.count

    def overrides(self, scene: int | None, trial_seed: int) -> str | None:
        if self.count is None:  # every trial its own scene
            return (
                None
                if self.vary == "layout"
                else scene_overrides("appearance", trial_seed, self.layout_seed)
            )
        return scene_overrides(self.vary, scene, self.layout_seed)

    def params(self) -> dict:
        return {k: v for k, v in vars(self).items() if v is not None}
