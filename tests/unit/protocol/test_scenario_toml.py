"""``protocol.scenario_toml``: scenarios written back to TOML and revised through the models."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest

from protocol.scenario import ScenarioError, load_scenario, parse_scenario
from protocol.scenario_toml import revised, scenario_toml, with_duration, write_scenario

SCENARIOS = Path(__file__).resolve().parents[3] / "scenarios"
SHIPPED = sorted(SCENARIOS.glob("*.toml"))


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.stem)
def test_every_shipped_scenario_round_trips(path: Path) -> None:
    sc = load_scenario(path)
    assert parse_scenario(tomllib.loads(scenario_toml(sc)), path.name) == sc


def test_a_shortened_copy_changes_only_the_duration(tmp_path: Path) -> None:
    source = SCENARIOS / "paper_ex3_circle_to_triangle.toml"
    path = with_duration(source, 3.5, tmp_path / "short.toml")
    short, full = load_scenario(path), load_scenario(source)
    assert short.duration_s == 3.5 and short.steps == round(3.5 / full.dt_s)
    assert short.formation is not None and short.formation.morph is not None
    assert full.formation is not None and full.formation.morph is not None
    assert short.formation.morph.duration_s == full.formation.morph.duration_s  # the morph's
    assert short.model_copy(update={"duration_s": full.duration_s}) == full
    (tmp_path / "none.toml").write_text("name = 'x'\n")
    with pytest.raises(ScenarioError):
        with_duration(tmp_path / "none.toml", 1.0, tmp_path / "out.toml")


def test_revised_validates_the_whole_model_again() -> None:
    sc = load_scenario(SCENARIOS / "paper_ex1_rigid.toml")
    with pytest.raises(ScenarioError, match="duration_s"):
        revised(sc, duration_s=-1.0)
    # A nested change made with the nested model's model_copy is validated too.
    with pytest.raises(ScenarioError, match=r"robots\.count"):
        revised(sc, robots=sc.robots.model_copy(update={"count": 0}))
    assert revised(sc, seed=3).seed == 3


def test_write_scenario_makes_the_directory(tmp_path: Path) -> None:
    sc = load_scenario(SCENARIOS / "paper_ex2_scale_rotate.toml")
    path = write_scenario(sc, tmp_path / "a" / "b.toml")
    assert load_scenario(path) == sc
