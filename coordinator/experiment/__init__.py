"""``safeform experiment``: sweep a latency x drop-rate grid with real processes.

One ``safeform run`` equivalent (``coordinator.run.launcher.launch_run``: the embedded router, the
sim and one process per robot) per cell and seed, one after the other (the runs are timed by
the wall clock in real-time mode; running two at once would make them share the CPU and
measure each other). Seeds are ``first_seed .. first_seed + seeds - 1`` (the channel model's
seed; ``first_seed`` 0 by default), so a cell's drops are the same in every sweep and a sweep
can be extended with more seeds later.

Outputs in ``out_dir``:

- ``<cell>/seed<k>/``: each run's directory (``run.mcap``, ``summary.json``, logs, and the
  report unless ``report=False``); ``<cell>`` is ``lat<latency>_drop<p>``.
- ``experiment.csv``: one row per run (``RUN_FIELDS``).
- ``experiment.md``: one row per cell, aggregated over the seeds (``aggregate``): the
  smallest minimum distance, the total collisions, means of the final goal and formation
  errors, of the median ADMM rounds, optimality gap and step latency, of the fallback and
  brake steps and of the sim's held and stale (held beyond their age bound) controls, the
  worst p99 step latency and the largest age bound a tick carried.
- ``experiment.png``: heat maps of the minimum distance and the collisions over the grid.

Modules: ``grid`` (the cells and the options, pure), ``table`` (one run's row, aggregation,
the CSV, markdown and heat map of a table, merging sweeps; plain data in and out, files
written only by ``write_outputs`` and ``merge_tables``), ``sweep`` (``run_experiment``: the
only part that starts processes).
"""
