"""Which packages the distribution holds; everything else is in pyproject.toml.

Every package and subpackage of the four import packages is found, not listed, so a new
subpackage cannot be left out of the wheel. The checkout's ``scenarios/`` directory is
installed as the data package ``safeform_scenarios`` (pyproject.toml's table cannot both find
packages and map a directory to another name), so the files users run as ``scenarios/*.toml``
in the checkout are the ones a wheel ships, with one copy of them in git.
"""

from setuptools import find_packages, setup

CODE_PACKAGES = ("agent", "coordinator", "protocol", "sim")
SCENARIO_PACKAGE = "safeform_scenarios"  # protocol.scenario_catalog.SCENARIO_PACKAGE

setup(
    packages=[*find_packages(include=[p + suffix for p in CODE_PACKAGES
                                      for suffix in ("", ".*")]),
              SCENARIO_PACKAGE],
    package_dir={SCENARIO_PACKAGE: "scenarios"},
    package_data={SCENARIO_PACKAGE: ["*.toml"]},
)
