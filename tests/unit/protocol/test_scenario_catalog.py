"""Shipped scenarios by name (``protocol.scenario_catalog``)."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

import pytest

from protocol.scenario import ScenarioError, load_scenario
from protocol.scenario_catalog import (
    DEFAULT_SCENARIO_NAME,
    SCENARIO_PACKAGE,
    find_scenario,
    shipped_names,
    shipped_path,
)

ROOT = Path(__file__).resolve().parents[3]
SCENARIOS = ROOT / "scenarios"


def test_the_data_package_is_the_checkouts_scenarios_directory() -> None:
    """setup.py maps ``scenarios/`` to the name the catalog reads (an editable install reads
    the checkout's files themselves)."""
    assert Path(str(resources.files(SCENARIO_PACKAGE))).resolve() == SCENARIOS.resolve()
    assert shipped_names() == sorted(p.stem for p in SCENARIOS.glob("*.toml"))
    assert DEFAULT_SCENARIO_NAME in shipped_names()


def test_every_shipped_scenario_is_named_after_its_file_and_loads() -> None:
    for name in shipped_names():
        assert load_scenario(shipped_path(name)).name == name


def test_a_name_finds_the_shipped_file_with_or_without_its_suffix(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)  # an empty directory: nothing there to find
    expected = (SCENARIOS / "paper_ex2_scale_rotate.toml").resolve()
    assert find_scenario("paper_ex2_scale_rotate").resolve() == expected
    assert find_scenario(Path("paper_ex2_scale_rotate.toml")).resolve() == expected


def test_a_path_that_exists_wins_over_a_name(tmp_path: Path,
                                             monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    own = tmp_path / "paper_ex1_rigid.toml"
    own.write_text((SCENARIOS / "paper_ex2_scale_rotate.toml").read_text())
    assert find_scenario("paper_ex1_rigid.toml") == Path("paper_ex1_rigid.toml")
    assert load_scenario(find_scenario("paper_ex1_rigid.toml")).name == "paper_ex2_scale_rotate"


def test_a_missing_path_with_a_directory_stays_a_path(tmp_path: Path) -> None:
    missing = tmp_path / "paper_ex1_rigid.toml"
    assert find_scenario(missing) == missing
    with pytest.raises(ScenarioError, match="cannot read"):
        load_scenario(find_scenario(missing))


def test_an_unknown_name_is_one_line_naming_every_shipped_scenario(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ScenarioError) as err:
        find_scenario("paper_ex9")
    text = str(err.value)
    assert "\n" not in text and text.startswith("paper_ex9: ")
    assert all(name in text for name in shipped_names())
