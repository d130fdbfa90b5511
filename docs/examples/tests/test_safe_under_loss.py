"""My scenario stays safe at 30 % loss and 20 ms latency on every link, in real time.

In memory: every robot's own step machine and the sim's rules on a virtual clock, with the
seeded faults, so the same seed gives the same run on any machine, however busy."""

from coordinator.api import shortened
from coordinator.testing.asserts import assert_completed, assert_safe


def test_safe_at_30_percent_loss(safeform_runs):
    scenario = shortened("paper_ex3_circle_to_triangle", 5.0)  # the morph binds from 3 s
    result = safeform_runs.complete(scenario, in_memory=True, mode="realtime", drop=0.3,
                                    latency_ms="20", seed=3)
    assert_completed(result)
    assert_safe(result)
    assert result.worst_share_miss_mps2 == 0.0  # every committed pair of shares kept its row
