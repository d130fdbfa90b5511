"""The wheel as a user installs it: built from the checkout, installed into a fresh venv, run
from an empty directory with no source tree anywhere on the path.

The fresh venv gets the wheel alone (``--no-deps``); its dependencies are the dev venv's,
reached through a directory of links to every entry of the dev venv's site-packages except
safeform's own (the editable install's finder and metadata), so nothing is downloaded or
reinstalled and nothing of the checkout can be imported. What that leaves untested, whether
pip resolves the wheel's requirements, is checked against the versions visible there.
The README's example tests (``docs/examples/tests``) run there too, as a user who copied
them runs them: pytest finds safeform's plugin through the wheel's entry point.
Cost, measured on the shared 2-core machine: about 30 s in all (building the wheel 6 s, the
venv and the install 1 s, the in-memory run 9 s, the cut run with real processes 9 s, the
rest 3 s), and the example tests 15 to 30 s (two short runs of processes, two in memory);
installing the dependencies anew would download and unpack about 350 MB of them.
"""

from __future__ import annotations

import email.parser
import json
import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from dataclasses import dataclass
from pathlib import Path

import pytest
from packaging.requirements import Requirement

from protocol.scenario_catalog import shipped_names
from tests.support import copy_source_tree

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[2]
CODE_PACKAGES = ("agent", "coordinator", "protocol", "sim")
EXAMPLE_TESTS = ROOT / "docs" / "examples" / "tests"
CUT_SCENARIO = "paper_ex2_scale_rotate"
CUT_DURATION_S = 1.0  # 20 steps: every process starts, ticks, controls and stops
COMMAND_TIMEOUT_S = 240.0  # a real-process run on a loaded 2-core machine, with headroom


@dataclass(frozen=True)
class Installed:
    wheel: Path
    python: Path
    safeform: Path
    env: dict[str, str]

    def run(self, argv: list[str], cwd: Path) -> subprocess.CompletedProcess[str]:
        return subprocess.run(argv, cwd=cwd, env=self.env, capture_output=True, text=True,
                              timeout=COMMAND_TIMEOUT_S, check=False)


def _own_entries(site_packages: Path) -> set[str]:
    """The dev venv's site-packages entries that are safeform's (its editable install)."""
    return {p.name for p in site_packages.iterdir()
            if p.name.startswith(("safeform-", "safeform_", "__editable__"))}


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> Installed:
    base = tmp_path_factory.mktemp("wheel")
    source = copy_source_tree(base / "source")
    dist = base / "dist"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--quiet", "-w",
                    str(dist), str(source)], check=True, capture_output=True, text=True)
    (wheel,) = dist.glob("safeform-*.whl")
    venv = base / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    python = venv / "bin" / "python"
    # This pip, run by the fresh interpreter, installs into the fresh venv.
    subprocess.run([sys.executable, "-m", "pip", "--python", str(python), "install",
                    "--no-deps", "--no-index", "--quiet", str(wheel)], check=True,
                   capture_output=True, text=True)
    dev_site = Path(sysconfig.get_paths()["purelib"])
    deps = base / "deps"
    deps.mkdir()
    for entry in sorted(set(os.listdir(dev_site)) - _own_entries(dev_site)):
        (deps / entry).symlink_to(dev_site / entry)
    fresh_site = Path(subprocess.run(
        [str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        check=True, capture_output=True, text=True).stdout.strip())
    # A path line in a .pth file only extends sys.path; the .pth files inside that directory
    # (the editable finder's among them, had it been linked) are not run.
    (fresh_site / "dev_dependencies.pth").write_text(f"{deps}\n")
    env = {k: v for k, v in os.environ.items()
           if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")}
    env.update(PYTHONNOUSERSITE="1", MPLBACKEND="Agg",
               PATH=f"{venv / 'bin'}{os.pathsep}{env.get('PATH', '')}")
    return Installed(wheel=wheel, python=python, safeform=venv / "bin" / "safeform", env=env)


def test_the_wheel_holds_every_package_and_every_scenario(installed: Installed) -> None:
    names = set(zipfile.ZipFile(installed.wheel).namelist())
    packages = sorted(str(init.relative_to(ROOT)) for pkg in CODE_PACKAGES
                      for init in (ROOT / pkg).rglob("__init__.py"))
    assert len(packages) > len(CODE_PACKAGES)  # subpackages exist to be left out
    assert [p for p in packages if p not in names] == []
    modules = sorted(str(m.relative_to(ROOT)) for pkg in CODE_PACKAGES
                     for m in (ROOT / pkg).rglob("*.py"))
    assert [m for m in modules if m not in names] == []
    scenarios = sorted(f"safeform_scenarios/{p.name}" for p in (ROOT / "scenarios").glob("*.toml"))
    assert scenarios and [s for s in scenarios if s not in names] == []


def test_nothing_of_the_checkout_is_imported(installed: Installed, tmp_path: Path) -> None:
    probe = ("import json, sys, agent, coordinator.cli, protocol, sim, safeform_scenarios, "
             "numpy, zenoh; print(json.dumps({'files': [m.__file__ for m in (agent, "
             "coordinator.cli, protocol, sim, safeform_scenarios)], 'path': sys.path}))")
    out = installed.run([str(installed.python), "-c", probe], tmp_path)
    assert out.returncode == 0, out.stderr
    seen = json.loads(out.stdout)
    venv = installed.python.parent.parent
    assert all(Path(f).is_relative_to(venv) for f in seen["files"]), seen["files"]
    assert not [p for p in seen["path"] if p and Path(p).resolve().is_relative_to(ROOT)]


def test_the_wheels_requirements_are_met_where_it_runs(installed: Installed,
                                                       tmp_path: Path) -> None:
    """What ``pip install`` would check, against the versions the fresh venv sees."""
    with zipfile.ZipFile(installed.wheel) as wheel:
        (meta,) = (n for n in wheel.namelist() if n.endswith(".dist-info/METADATA"))
        headers = email.parser.Parser().parsestr(wheel.read(meta).decode())
    requirements = [Requirement(text) for text in headers.get_all("Requires-Dist") or []]
    required = [r for r in requirements if r.marker is None or r.marker.evaluate({"extra": ""})]
    assert required
    probe = ("import json, sys; from importlib import metadata\n"
             "def version(name):\n"
             "    try:\n"
             "        return metadata.version(name)\n"
             "    except metadata.PackageNotFoundError:\n"
             "        return None\n"
             "print(json.dumps({n: version(n) for n in sys.argv[1:]}))\n")
    out = installed.run([str(installed.python), "-c", probe, *(r.name for r in required)],
                        tmp_path)
    assert out.returncode == 0, out.stderr
    versions = json.loads(out.stdout)
    unmet = [f"{r} (found {versions[r.name]})" for r in required
             if versions[r.name] is None or not r.specifier.contains(versions[r.name],
                                                                     prereleases=True)]
    assert unmet == []


def test_scenarios_are_listed_and_found_by_name_from_anywhere(installed: Installed,
                                                              tmp_path: Path) -> None:
    listed = installed.run([str(installed.safeform), "scenarios"], tmp_path)
    assert listed.returncode == 0, listed.stderr
    rows = {line.split()[0]: line.split(None, 1)[1] for line in listed.stdout.splitlines()}
    assert sorted(rows) == shipped_names()
    assert all(rows.values())  # every one has its description
    unknown = installed.run([str(installed.safeform), "run", "no_such_scenario"], tmp_path)
    assert unknown.returncode == 2
    assert len(unknown.stderr.strip().splitlines()) == 1
    assert CUT_SCENARIO in unknown.stderr and "no_such_scenario" in unknown.stderr
    # A shipped name is found and loaded (the option check comes after loading): the error
    # is about the options, not the scenario.
    named = installed.run([str(installed.safeform), "run", CUT_SCENARIO, "--in-memory",
                           "--hosts"], tmp_path)
    assert named.returncode == 2
    assert "--hosts" in named.stderr and "scenario" not in named.stderr, named.stderr


def _check_record(run_dir: Path) -> dict[str, object]:
    assert (run_dir / "run.mcap").is_file()
    summary: dict[str, object] = json.loads((run_dir / "summary.json").read_text())
    assert summary["exit"] == "completed"
    assert summary["collisions"] == 0
    return summary


def test_the_default_scenario_runs_in_memory_from_an_empty_directory(
        installed: Installed, tmp_path: Path) -> None:
    out = installed.run([str(installed.safeform), "run", "--in-memory", "--no-report",
                         "--central-steps", "0", "--out", "record"], tmp_path)
    assert out.returncode == 0, out.stdout + out.stderr
    summary = _check_record(tmp_path / "record")
    # The shipped file, read from the installed package.
    assert Path(str(summary["scenario_path"])).is_relative_to(installed.python.parent.parent)


def test_a_shipped_scenario_cut_short_runs_with_real_processes(installed: Installed,
                                                               tmp_path: Path) -> None:
    cut = ("from pathlib import Path\n"
           "from protocol.scenario import load_scenario\n"
           "from protocol.scenario_catalog import shipped_path\n"
           "from protocol.scenario_toml import revised, write_scenario\n"
           f"base = load_scenario(shipped_path({CUT_SCENARIO!r}))\n"
           f"write_scenario(revised(base, duration_s={CUT_DURATION_S}), Path('cut.toml'))\n")
    made = installed.run([str(installed.python), "-c", cut], tmp_path)
    assert made.returncode == 0, made.stderr
    out = installed.run([str(installed.safeform), "run", "cut.toml", "--no-report",
                         "--central-steps", "0", "--out", "record"], tmp_path)
    assert out.returncode == 0, out.stdout + out.stderr
    _check_record(tmp_path / "record")
    assert sorted(p.name for p in (tmp_path / "record" / "logs").glob("*.log")) == sorted(
        ["sim.log", *(f"robot-{i}.log" for i in range(5))])


def test_the_readmes_example_tests_pass_against_the_wheel(installed: Installed,
                                                          tmp_path: Path) -> None:
    examples = shutil.copytree(EXAMPLE_TESTS, tmp_path / "tests",
                               ignore=shutil.ignore_patterns("__pycache__"))
    out = installed.run([str(installed.python), "-m", "pytest", "-q", "-p", "no:cacheprovider",
                         str(examples)], tmp_path)
    assert out.returncode == 0, out.stdout + out.stderr
    collected = sorted(p.name for p in examples.glob("test_*.py"))
    assert collected == ["test_command_applied.py", "test_crash_survived.py",
                         "test_formation_kept.py", "test_safe_under_loss.py"]
    assert "5 passed" in out.stdout, out.stdout
