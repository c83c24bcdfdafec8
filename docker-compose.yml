# One ddfsim run of launch_configs/default.yaml (5 robots) as containers: the same topology
# as `ddfsim run --mode processes` (a router, the world, one agent per robot), on one
# Docker network. Every client connects to the router by its service name; Docker carries
# no multicast, so scouting is off everywhere and endpoints are explicit.
#
#   docker compose build && docker compose run --rm world; docker compose down
#
# `run world` starts router and agents (its depends_on), runs the world in the foreground
# and returns its exit code; the agents leave on the world's stop, `down` removes the rest.
# (`up --abort-on-container-exit` would race: the agents exit on the stop just before the
# world does.) The run folder appears in ./runs/compose/. For a pool layout instead, replace
# the agent services by e.g. `ddfsim agent ... --robots 0-2` and `... --robots 3-4`.
# Checked statically by tests/test_compose.py (no Docker engine on the CI machine).

name: ddfsim

x-ddfsim: &ddfsim
  build: .
  image: ddfsim:latest
  environment:
    OPENBLAS_NUM_THREADS: "1"
    OMP_NUM_THREADS: "1"
  volumes:
    - ./launch_configs:/app/launch_configs:ro
  depends_on:
    - router

services:
  router:
    # zenohd of the same version as the eclipse-zenoh Python package (pyproject.toml).
    image: eclipse/zenoh:1.10.2
    command:
      - --config
      - /zenoh/router.json5
      - --listen
      - tcp/0.0.0.0:7447
      - --no-multicast-scouting
    volumes:
      - ./launch_configs/zenoh:/zenoh:ro
    expose:
      - "7447"

  world:
    <<: *ddfsim
    command: [ddfsim, world, launch_configs/default.yaml,
              --connect, "tcp/router:7447", --run-id, compose,
              --out, /runs/compose, --join-timeout, "120"]
    volumes:
      - ./launch_configs:/app/launch_configs:ro
      - ./runs:/runs
    # `docker compose run world` then starts the router and every agent first.
    depends_on: [router, agent-0, agent-1, agent-2, agent-3, agent-4]

  agent-0:
    <<: *ddfsim
    command: [ddfsim, agent, launch_configs/default.yaml, --robot, "0",
              --connect, "tcp/router:7447", --run-id, compose]
  agent-1:
    <<: *ddfsim
    command: [ddfsim, agent, launch_configs/default.yaml, --robot, "1",
              --connect, "tcp/router:7447", --run-id, compose]
  agent-2:
    <<: *ddfsim
    command: [ddfsim, agent, launch_configs/default.yaml, --robot, "2",
              --connect, "tcp/router:7447", --run-id, compose]
  agent-3:
    <<: *ddfsim
    command: [ddfsim, agent, launch_configs/default.yaml, --robot, "3",
              --connect, "tcp/router:7447", --run-id, compose]
  agent-4:
    <<: *ddfsim
    command: [ddfsim, agent, launch_configs/default.yaml, --robot, "4",
              --connect, "tcp/router:7447", --run-id, compose]
