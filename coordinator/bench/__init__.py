"""``safeform bench``: what a control step costs, against the number of robots N.

For every N it runs the real thing (a Zenoh router, the sim and N robot processes on loopback,
no injected faults; the router a process of its own, ``coordinator.bench.router``, whose client
the coordinator is, so the coordinator's CPU is its own work and not the relaying) through
``coordinator.run.launcher.launch_run`` and measures, per control step: wall time from the
coordinator receiving tick k to it receiving the last of the N controls of step k, ADMM rounds,
the committed controls' optimality gap to the centralized QP on the same recorded states (and
that QP's solve time), the half-split filter's gap, and per robot the CPU time, messages and
bytes sent and received, and the peak resident memory of every process.

N = 5 runs the paper's example 3; other N run a ring formation derived from
``scenarios/scale_20_formation.toml`` (same spacing, same proximity coupling with at most 6
coupled neighbours), so the work per robot is comparable across N.

It also measures the one-hop latency of the stack (two subprocesses ping-ponging 200-byte
payloads through the same router with the same asyncio hand-over as the robots), so each step
can be compared with its floor, ``rounds x one-hop latency + local solve time``.

Where the numbers come from:

- step wall time, controls, states, ``u_des``: the run's record (``coordinator.record.writer``);
- rounds and local solve time: the robots' telemetry (``rounds``, ``solve_time_s``);
- CPU time and peak RSS: ``/proc/<pid>/stat`` (utime + stime) and ``/proc/<pid>/status``
  (``VmHWM``) of every child, read at the tick that opens the measured window and at the
  last tick before the final one (the children are still alive then);
- messages and bytes: a subscriber in the router's own session (in the router's process, so
  it is not charged to the coordinator) counts every payload on the run's keys on the Zenoh
  thread (no hand-over; only states are decoded, for their cell); "received" per robot is
  what the router delivers to it: its ticks, the ADMM payloads on the keys it subscribes to,
  and the states on the grid cells it subscribes to (``agent.hearing``: "states in").

The issue's targets are ratios inside one bench run, because this machine's speed varies
several-fold from day to day: after every distributed run the in-memory runner
(``coordinator.reference.inmemory``, the robots' own step machines with no IO) runs the same
scenario file, clock mode and step window in a child process, and a robot's CPU per step over
its CPU per robot-step is the run's IO overhead; the coordinator's CPU per step is given in the
same unit; per-robot CPU and bytes in at N are divided by the 5-robot ring's in lock-step (the
bench adds that run when some N > 5 is run and the 5-robot workload is example 3). The
1-minute load average is recorded at the start and end of every run. ``bench.md`` opens with
the targets table: figure, measured, target, met?

Modules: ``runner`` (the command), ``scenarios`` (what runs), ``pingpong`` (the latency probe
and its child process), ``proc`` (``/proc`` readings), ``traffic`` (the payload counter),
``probe`` (the measured window), ``compare`` (from a record to the numbers), ``router`` (the
router process and its counter), ``inmemory_cost`` (the in-memory runner's CPU per robot-step
and its child process), ``results`` (the data and its JSON), ``targets`` (the target ratios and
the table of target numbers), ``render`` and ``plots`` (``bench.md``, ``bench.png``),
``machine`` (the machine and the commit), ``solve_cost`` (``--solve-cost``: what one OSQP solve
costs, per candidate setting, against a dense active-set reference), ``least_violation_cost``
(``--least-violation``: a commit's least-violation solve, DAQP against OSQP). The pure parts
are unit-tested; benchmarks are never run as timed tests.
"""
