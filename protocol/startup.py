"""Around a process's start-up imports: the cyclic garbage collector off while it imports,
then everything those imports made frozen out of its reach (``gc.freeze``).

A run starts one process per robot and the sim at once, on the same cores: each imports numpy,
scipy (OSQP's), pydantic and zenoh, which make about a hundred thousand tracked objects that
live as long as the process, and the collector would walk all of them again and again while
they are made, at every later full collection and once more at exit. Nothing imported is
garbage: off and frozen, a robot process imports in about two thirds of the CPU time (0.75 ->
0.47 s here) and exits within about 0.1 s of its last tick instead of up to a second.
"""

from __future__ import annotations

import contextlib
import gc
from collections.abc import Iterator


@contextlib.contextmanager
def imports_uncollected(program: bool = True) -> Iterator[None]:
    """Inside: no cyclic collection. On leaving: every object alive is frozen (never collected
    or walked again: the modules live as long as the process) and the collector is back on for
    what the process makes from then on. ``program`` False (a module imported by another
    program, a test's): nothing is done, the importer's collector is its own."""
    if not program:
        yield
        return
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        gc.freeze()
        if was_enabled:
            gc.enable()
