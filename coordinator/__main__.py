"""``python -m coordinator``: the same command line as the ``safeform`` console script."""

from coordinator.cli import main

main()
