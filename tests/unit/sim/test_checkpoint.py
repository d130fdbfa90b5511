"""The sim's checkpoint (``sim.checkpoint``): exact round trip, atomic replacement, and the
errors a bad file gives."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from sim import checkpoint as ckpt


def _checkpoint(rng: np.random.Generator, applied: bool = True) -> ckpt.Checkpoint:
    n, dim = 5, 2
    return ckpt.Checkpoint(
        run="r-1", scenario="ex3", mode="realtime", step=42, t_s=2.1,
        p_m=rng.normal(size=(n, dim)) * 1e3, v_mps=rng.normal(size=(n, dim)),
        u_latched_mps2=rng.normal(size=(n, dim)),
        u_applied_mps2=rng.normal(size=(n, dim)) if applied else None,
        source_step=(41, 40, -1, 41, 41), counters={"held": 3, "late": 1}, braked=(2,))


def test_round_trip_is_bit_exact() -> None:
    rng = np.random.default_rng(1)
    for applied in (True, False):
        cp = _checkpoint(rng, applied)
        back = ckpt.from_json(ckpt.to_json(cp))
        for name in ("p_m", "v_mps", "u_latched_mps2"):
            assert np.array_equal(getattr(back, name), getattr(cp, name))  # repr floats
        if applied:
            assert back.u_applied_mps2 is not None and cp.u_applied_mps2 is not None
            assert np.array_equal(back.u_applied_mps2, cp.u_applied_mps2)
        else:
            assert back.u_applied_mps2 is None
        assert (back.run, back.scenario, back.mode, back.step, back.t_s) == \
            (cp.run, cp.scenario, cp.mode, cp.step, cp.t_s)
        assert back.source_step == cp.source_step and back.counters == cp.counters
        assert back.braked == cp.braked == (2,)
        assert back.fits(5, 2) and not back.fits(4, 2) and not back.fits(5, 3)


def test_write_atomic_replaces_in_one_rename(tmp_path: Path) -> None:
    path = tmp_path / "checkpoint.json"
    rng = np.random.default_rng(2)
    first, second = _checkpoint(rng), _checkpoint(rng)
    ckpt.write_atomic(path, ckpt.to_json(first))
    ckpt.write_atomic(path, ckpt.to_json(second))
    assert np.array_equal(ckpt.read(path).p_m, second.p_m)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint.json"]  # no tmp left


@pytest.mark.parametrize("mutate", [
    lambda d: d.update(format_version=99),
    lambda d: d.pop("p_m"),
    lambda d: d.update(p_m=[[1.0, None]]),
    lambda d: d.update(v_mps="fast"),
    lambda d: d.update(step=-1),
    lambda d: d.update(step=1.5),
    lambda d: d.update(source_step=["x"]),
])
def test_bad_checkpoints_are_errors_not_crashes(mutate: object) -> None:
    data = json.loads(ckpt.to_json(_checkpoint(np.random.default_rng(3))))
    assert callable(mutate)
    mutate(data)
    with pytest.raises(ckpt.CheckpointError):
        ckpt.from_json(json.dumps(data))


def test_unreadable_and_non_json_files_are_checkpoint_errors(tmp_path: Path) -> None:
    with pytest.raises(ckpt.CheckpointError):
        ckpt.read(tmp_path / "missing.json")
    with pytest.raises(ckpt.CheckpointError):
        ckpt.from_json("{not json")
    with pytest.raises(ckpt.CheckpointError):
        ckpt.from_json("[1, 2]")
