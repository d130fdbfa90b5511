# safeform across containers (DESIGN.md §7): the official zenohd as router, and the sim, the
# coordinator and one robot per container, each a Zenoh client of tcp/zenohd:7447.
#
#   docker compose up --build --abort-on-container-exit --exit-code-from coordinator
#
# The record lands in ./runs/compose (run.mcap, summary.json). The coordinator runs with
# --no-launch: it records and monitors the run but starts no processes, because compose
# starts them. For another scenario, change the scenario path in every command and keep one
# agent-N service per robot (tests/unit/test_compose.py checks that they agree).
# Set SAFEFORM_KEY in the environment to sign every payload (HMAC-SHA256).
#
# The zenohd tag is pinned to the 1.10 line, the line of the eclipse-zenoh 1.10.x client
# the processes install from PyPI; bump both together.

name: safeform

x-safeform: &safeform
  build:
    context: .
    dockerfile: Dockerfile
  image: safeform:0.1.0
  init: true  # forward SIGTERM/SIGINT to python, reap children
  environment:
    SAFEFORM_KEY: ${SAFEFORM_KEY:-}
  depends_on:
    - zenohd

services:
  zenohd:
    image: eclipse/zenoh:1.10.1
    command: ["--listen", "tcp/0.0.0.0:7447", "--no-multicast-scouting"]
    ports:
      - "7447:7447"  # so robots or tools outside compose can join the same router

  coordinator:
    <<: *safeform
    command: ["safeform", "run", "scenarios/paper_ex3_circle_to_triangle.toml",
              "--router", "tcp/zenohd:7447", "--out", "/runs/compose", "--run-id", "compose",
              "--no-launch"]
    volumes:
      - ./runs:/runs

  # The sim starts ticking once every robot's liveliness token is up; starting it after the
  # coordinator and the robots lets the coordinator subscribe before tick 0.
  sim:
    <<: *safeform
    command: ["python", "-m", "sim", "--scenario", "scenarios/paper_ex3_circle_to_triangle.toml",
              "--run", "compose", "--connect", "tcp/zenohd:7447"]
    depends_on: [zenohd, coordinator, agent-0, agent-1, agent-2, agent-3, agent-4]

  agent-0:
    <<: *safeform
    command: ["python", "-m", "agent", "--id", "0",
              "--scenario", "scenarios/paper_ex3_circle_to_triangle.toml",
              "--run", "compose", "--connect", "tcp/zenohd:7447"]
    depends_on: [zenohd, coordinator]

  agent-1:
    <<: *safeform
    command: ["python", "-m", "agent", "--id", "1",
              "--scenario", "scenarios/paper_ex3_circle_to_triangle.toml",
              "--run", "compose", "--connect", "tcp/zenohd:7447"]
    depends_on: [zenohd, coordinator]

  agent-2:
    <<: *safeform
    command: ["python", "-m", "agent", "--id", "2",
              "--scenario", "scenarios/paper_ex3_circle_to_triangle.toml",
              "--run", "compose", "--connect", "tcp/zenohd:7447"]
    depends_on: [zenohd, coordinator]

  agent-3:
    <<: *safeform
    command: ["python", "-m", "agent", "--id", "3",
              "--scenario", "scenarios/paper_ex3_circle_to_triangle.toml",
              "--run", "compose", "--connect", "tcp/zenohd:7447"]
    depends_on: [zenohd, coordinator]

  agent-4:
    <<: *safeform
    command: ["python", "-m", "agent", "--id", "4",
              "--scenario", "scenarios/paper_ex3_circle_to_triangle.toml",
              "--run", "compose", "--connect", "tcp/zenohd:7447"]
    depends_on: [zenohd, coordinator]
