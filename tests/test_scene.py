"""Scene variation: the layout and the appearance have their own seeds, and only the asked
one changes."""

from pathlib import Path

import numpy as np
import pytest

from n2m_drake.scenario import load_scenario
from n2m_drake.scene import layout_rng, randomize_directives
from n2m_drake.station import build_station

DIAGRAMS = Path(__file__).resolve().parent.parent / "diagrams"
TABLE_TOP = "table::top_visual"


def pick(text: str = ""):
    return load_scenario(filename=DIAGRAMS / "pick.yaml", data=text or None)


def diffuse(station, name: str) -> tuple[float, ...]:
    inspector = station.scene_graph.model_inspector()
    for g in inspector.GetAllGeometryIds():
        if inspector.GetName(g) == name:
            rgba = inspector.GetPerceptionProperties(g).GetProperty("phong", "diffuse")
            return (rgba.r(), rgba.g(), rgba.b())
    raise KeyError(name)


def offsets(scenario):
    return randomize_directives(scenario.directives, scenario.randomization, layout_rng(scenario))[
        1
    ]


def test_layout_seed_fixes_the_layout_whatever_the_seed():
    fixed = [offsets(pick(f"{{seed: {s}, layout_seed: 7}}")) for s in (0, 1, 2)]
    assert fixed[0] == fixed[1] == fixed[2]
    assert fixed[0] == offsets(pick("{seed: 7}"))  # layout_seed 7 is seed 7's layout
    assert offsets(pick("{seed: 0}")) != offsets(pick("{seed: 1}"))


def test_without_an_appearance_seed_the_models_keep_their_colours():
    station = build_station(pick())
    assert station.scene_appearance == {}
    assert diffuse(station, TABLE_TOP) == pytest.approx((0.72, 0.55, 0.36), abs=1e-6)


def test_appearance_seed_recolours_the_listed_models_only_and_is_repeatable():
    a = build_station(pick("{appearance_seed: 3}"))
    b = build_station(pick("{appearance_seed: 3}"))
    c = build_station(pick("{appearance_seed: 4}"))
    assert set(a.scene_appearance) == {"table", "room"}
    assert diffuse(a, TABLE_TOP) == diffuse(b, TABLE_TOP) != diffuse(c, TABLE_TOP)
    assert diffuse(a, TABLE_TOP) != pytest.approx((0.72, 0.55, 0.36), abs=1e-3)
    # The four legs shared a colour and still share one; the box (not listed) keeps its own.
    legs = {diffuse(a, f"table::leg{i}_visual") for i in range(1, 5)}
    assert len(legs) == 1
    assert diffuse(a, "chip_box::box_visual") == diffuse(
        build_station(pick()), "chip_box::box_visual"
    )
    # The layout does not depend on the appearance.
    assert a.scene_offsets == build_station(pick()).scene_offsets


def test_recoloured_scene_renders_in_its_new_colours_with_the_robot_still_masked():
    scenario = pick("{randomization: [], appearance_seed: 5}")
    station = build_station(scenario)
    plain = build_station(pick("{randomization: []}"))
    clouds = []
    for s in (station, plain):
        context = s.diagram.CreateDefaultContext()
        clouds.append(s.capture_cloud(context))
    recoloured, original = clouds
    # Same geometry (same depth, same robot mask), other colours.
    assert len(recoloured) == len(original)
    np.testing.assert_allclose(recoloured.xyz, original.xyz, atol=1e-5)
    assert np.mean(np.any(recoloured.rgb != original.rgb, axis=1)) > 0.5
