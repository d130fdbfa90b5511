"""``safeform experiment``: sweep a latency x drop-rate grid with real processes or in memory.

One ``safeform run`` equivalent (``coordinator.run.launcher.launch_run``: the embedded router, the
sim and one process per robot) per cell and seed, one after the other (the runs are timed by
the wall clock in real-time mode; running two at once would make them share the CPU and
measure each other). With ``in_memory`` one ``safeform run --in-memory`` equivalent instead
(the in-memory reference on its virtual clock, recorded and summarised as a real run; the
same sweep gives the same table), ``jobs`` of them at once in spawned worker processes (the
rows in the sweep's order, so the table does not depend on ``jobs``). Seeds are
``first_seed .. first_seed + seeds - 1`` (the channel model's seed; ``first_seed`` 0 by
default), so a cell's drops are the same in every sweep and a sweep can be extended with more
seeds later.

Outputs in ``out_dir``:

- ``<cell>/seed<k>/``: each run's directory (``run.mcap``, ``summary.json``, logs, and the
  report unless ``report=False``); ``<cell>`` is ``lat<latency>_drop<p>``.
- ``experiment.csv``: one row per run (``RUN_FIELDS``).
- ``experiment.md``: one row per cell, aggregated over the seeds (``aggregate``): the
  smallest minimum distance, the total collisions, means of the final goal and formation
  errors, of the median ADMM rounds, optimality gap and step latency, of the fallback and
  brake steps, of the braked-or-fallback fraction of robot-steps (the summary's
  ``fallback_fraction``) and of the sim's held and stale (held beyond their age bound)
  controls, the worst p99 step latency and the largest age bound a tick carried; in memory,
  the worst miss of a collision row by committed shares.
- ``experiment.png``: heat maps of the minimum distance and the collisions over the grid.

A table holds one scenario, clock mode and runner (real processes or in memory); sweeps of
another are refused rather than merged into it.

Modules: ``grid`` (the cells, the options and the runs they plan, pure), ``table`` (one run's
row, aggregation, the CSV, markdown and heat map of a table, merging sweeps; plain data in and
out, files written only by ``write_outputs`` and ``merge_tables``), ``inmemory`` (one run in
memory, in whichever process calls it), ``sweep`` (``run_experiment``: the only part that
starts processes, the runs' or the workers').
"""
