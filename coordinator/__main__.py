"""``python -m coordinator``: the same command line as the ``safeform`` console script."""

from protocol.startup import imports_uncollected

with imports_uncollected():  # see protocol.startup
    from coordinator.cli import main

main()
