# One ddfsim run of launch_configs/default.yaml (5 robots) as containers: the same topology
# as `ddfsim run --mode processes` (a router, the world, one agent per robot), on one
# Docker network, with the run's credentials and mutual TLS on every link (as across
# machines: docs/reliability.md). Every client connects to the router by its service name;
# Docker carries no multicast, so scouting is off everywhere and endpoints are explicit.
#
#   docker compose build && docker compose run --rm world; docker compose down -v
#
# `credentials` runs first (`ddfsim credentials ... --tls router`: per-process users, the
# router's access control list, the run's own CA and certificates, into the `creds`
# volume, every file mode 0600); `run world` then starts router and agents (its
# depends_on), runs the world in the foreground and returns its exit code; the agents leave
# on the world's stop, `down -v` removes the rest and the credentials. (`up
# --abort-on-container-exit` would race: the agents exit on the stop just before the world
# does.) The run folder appears in ./runs/compose/. For a pool layout instead, make the
# credentials with `--pools 2` and replace the agent services by `ddfsim agent ...
# --robots 0-2 --credentials /creds/pool-0-2.json` and the same for 3-4.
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
    - creds:/creds:ro
  depends_on:
    credentials:
      condition: service_completed_successfully
    router:
      condition: service_started

services:
  credentials:
    build: .
    image: ddfsim:latest
    command: [ddfsim, credentials, launch_configs/default.yaml, --run-id, compose,
              --out, /creds, --tls, router]
    volumes:
      - ./launch_configs:/app/launch_configs:ro
      - creds:/creds

  router:
    <<: *ddfsim
    # The run's router (a zenoh session in router mode, launch_configs/zenoh/router.json5):
    # mutual TLS, only the run's users, each on its own keys.
    command: [ddfsim, router, --listen, "tls/0.0.0.0:7447",
              --credentials, /creds/router.json]
    depends_on:
      credentials:
        condition: service_completed_successfully
    expose:
      - "7447"

  world:
    <<: *ddfsim
    command: [ddfsim, world, launch_configs/default.yaml,
              --connect, "tls/router:7447", --run-id, compose,
              --credentials, /creds/world.json,
              --out, /runs/compose, --join-timeout, "120"]
    volumes:
      - ./launch_configs:/app/launch_configs:ro
      - creds:/creds:ro
      - ./runs:/runs
    # `docker compose run world` then starts the router and every agent first.
    depends_on:
      credentials:
        condition: service_completed_successfully
      router:
        condition: service_started
      agent-0:
        condition: service_started
      agent-1:
        condition: service_started
      agent-2:
        condition: service_started
      agent-3:
        condition: service_started
      agent-4:
        condition: service_started

  agent-0:
    <<: *ddfsim
    command: [ddfsim, agent, launch_configs/default.yaml, --robot, "0",
              --connect, "tls/router:7447", --run-id, compose,
              --credentials, /creds/agent-0.json]

  agent-1:
    <<: *ddfsim
    command: [ddfsim, agent, launch_configs/default.yaml, --robot, "1",
              --connect, "tls/router:7447", --run-id, compose,
              --credentials, /creds/agent-1.json]

  agent-2:
    <<: *ddfsim
    command: [ddfsim, agent, launch_configs/default.yaml, --robot, "2",
              --connect, "tls/router:7447", --run-id, compose,
              --credentials, /creds/agent-2.json]

  agent-3:
    <<: *ddfsim
    command: [ddfsim, agent, launch_configs/default.yaml, --robot, "3",
              --connect, "tls/router:7447", --run-id, compose,
              --credentials, /creds/agent-3.json]

  agent-4:
    <<: *ddfsim
    command: [ddfsim, agent, launch_configs/default.yaml, --robot, "4",
              --connect, "tls/router:7447", --run-id, compose,
              --credentials, /creds/agent-4.json]

volumes:
  creds: {}
