"""The traffic counter's states follow the grid (``agent.hearing``): a state reaches the
robots whose cells hold it, the sender's formation neighbours, and every robot on ``any``."""

from __future__ import annotations

from agent.hearing import Hearing
from coordinator.bench.scenarios import bench_scenario
from coordinator.bench.traffic import TrafficCounter
from protocol import keys
from protocol.messages import RobotState
from protocol.transport import Outbound


def _state(counter: TrafficCounter, out: list[Outbound], grid: Hearing, robot: int, step: int,
           p: tuple[float, float], v: tuple[float, float] = (0.0, 0.0)) -> None:
    state = RobotState(step=step, t_s=0.05 * step, robot=robot, p=p, v=v)
    key = keys.robot_state("r", robot, grid.publish_cell(p, v))
    payload = out[robot].encode(state)
    counter.count_robot_key(key[len(keys.run_root("r")) + 1:], len(payload), payload)


def test_a_state_reaches_the_cells_near_it_the_formation_and_any() -> None:
    scenario = bench_scenario(6, 10, ring=True, spacing_m=40.0)
    grid = Hearing.for_scenario(scenario)
    counter = TrafficCounter(6, grid)
    out = [Outbound(f"robot/{i}", key=None) for i in range(6)]
    far = 10.0 * grid.cell_m
    # Robots 0 and 3 share a spot, the others are far from each other; the ring's formation
    # neighbours of 0 are 1 and 5.
    spots = [(0.0, 0.0), (far, 0.0), (0.0, far), (1.0, 0.0), (far, far), (-far, 0.0)]
    assert set(grid.formation[0]) == {1, 5}
    for i, spot in enumerate(spots):
        _state(counter, out, grid, i, 0, spot)
    counter.start()
    for i, spot in enumerate(spots):
        fast = (0.0, 2.0 * grid.speed_bound_mps) if i == 4 else (0.0, 0.0)
        _state(counter, out, grid, i, 1, spot, fast)
    counter.stop()
    # 0 gets 3 (its cell), 1 and 5 (formation), 4 (any); 3 gets 0 (its cell), 2 and 4
    # (formation; 4 on any too, delivered once); 1, 2 their formation neighbours and 4; 4 and
    # 5 their formation neighbours only.
    assert list(counter._states_in()[:, 0]) == [4, 3, 3, 3, 2, 2]
    assert counter.per_robot(steps=1).states_in == 3.0
