# safeform across containers: the official zenohd as router, and the sim, the coordinator and
# one robot per container, each a Zenoh client of tcp/zenohd:7447. Needs Docker Compose v2.17
# or later (the top-level `name:`, `docker compose wait`). What to run (README, "docker
# compose"; tests/integration/test_compose_stack.py runs exactly that):
#
#   mkdir -p runs/compose
#   docker compose up --build --detach
#   docker compose wait --down-project coordinator
#
# The record lands in ./runs/compose (run.mcap, summary.json); the last command exits with the
# coordinator's status. The coordinator runs with --no-launch: it records and monitors the run
# but starts no processes, because compose starts them, and it reads lost robots off their
# liveliness and controls. For another scenario, change the scenario name in every command
# and keep one agent-N service per robot (tests/unit/coordinator/test_compose.py checks that
# they agree). Set SAFEFORM_KEY in the environment to sign every payload (HMAC-SHA256); unset,
# the run is unsigned.
#
# The zenohd tag is the eclipse-zenoh version pyproject.toml pins the client to (the same
# test checks): bump both together.

name: safeform

x-safeform: &safeform
  build:
    context: .
    dockerfile: Dockerfile
  image: safeform:0.1.0
  init: true  # forward SIGTERM/SIGINT to python, reap children
  environment:
    - SAFEFORM_KEY  # passed through when set, absent when not (no interpolation to go wrong)
  depends_on:
    - zenohd

# A robot whose process dies (a crash, kill -9 inside its container) exits non-zero and is
# started again, at most 3 times (the launcher's MAX_RESTARTS for --restart-crashed); it
# rejoins from the sim's next tick. `docker kill` and `docker stop` are stops by hand, which
# Docker does not restart.
x-robot: &robot
  <<: *safeform
  restart: on-failure:3
  depends_on: [zenohd, coordinator]

services:
  zenohd:
    image: eclipse/zenoh:1.10.2
    command: ["--listen", "tcp/0.0.0.0:7447", "--no-multicast-scouting"]
    ports:
      - "7447:7447"  # so robots or tools outside compose can join the same router

  coordinator:
    <<: *safeform
    command: ["safeform", "run", "paper_ex3_circle_to_triangle",
              "--router", "tcp/zenohd:7447", "--out", "/runs/compose", "--run-id", "compose",
              "--no-launch"]
    volumes:
      - ./runs:/runs  # a bind mount: nothing is left behind in anonymous volumes
    # Stopped early (docker compose down, Ctrl-C), it still writes the record and the
    # summary of what it saw (a few seconds, without the central comparison).
    stop_grace_period: 30s

  # The sim starts ticking once every robot's liveliness token is up; starting it after the
  # coordinator and the robots lets the coordinator subscribe before tick 0.
  sim:
    <<: *safeform
    command: ["python", "-m", "sim", "--scenario", "paper_ex3_circle_to_triangle",
              "--run", "compose", "--connect", "tcp/zenohd:7447"]
    depends_on: [zenohd, coordinator, agent-0, agent-1, agent-2, agent-3, agent-4]

  agent-0:
    <<: *robot
    command: ["python", "-m", "agent", "--id", "0", "--scenario", "paper_ex3_circle_to_triangle",
              "--run", "compose", "--connect", "tcp/zenohd:7447"]

  agent-1:
    <<: *robot
    command: ["python", "-m", "agent", "--id", "1", "--scenario", "paper_ex3_circle_to_triangle",
              "--run", "compose", "--connect", "tcp/zenohd:7447"]

  agent-2:
    <<: *robot
    command: ["python", "-m", "agent", "--id", "2", "--scenario", "paper_ex3_circle_to_triangle",
              "--run", "compose", "--connect", "tcp/zenohd:7447"]

  agent-3:
    <<: *robot
    command: ["python", "-m", "agent", "--id", "3", "--scenario", "paper_ex3_circle_to_triangle",
              "--run", "compose", "--connect", "tcp/zenohd:7447"]

  agent-4:
    <<: *robot
    command: ["python", "-m", "agent", "--id", "4", "--scenario", "paper_ex3_circle_to_triangle",
              "--run", "compose", "--connect", "tcp/zenohd:7447"]
