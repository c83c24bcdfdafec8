"""docker-compose.yml and Dockerfile, checked statically (no Docker engine runs here).

Holds: the services are there (credentials, router, world, one agent per robot of
default.yaml); every command is a real ``ddfsim`` sub-command the CLI parser accepts; every
config path exists in the repository (resolved through the service's volume mounts); the
credentials service makes the run's users and mutual-TLS certificates for the router's
service name into the volume every other service mounts, and runs to completion before
them; every client connects to the one router endpoint over TLS, by service name, on the
port the router listens on, with its own process's credentials; multicast scouting is off;
the image installs the pinned eclipse-zenoh.
"""

from __future__ import annotations

import importlib.metadata
import re
from pathlib import Path, PurePosixPath

import pytest
import yaml

from common import config as cfgmod
from ddfsim.cli import build_parser
from ddfsim.cmd_agent import parse_robots

ROOT = Path(__file__).resolve().parents[1]
WORKDIR = PurePosixPath("/app")  # the Dockerfile's WORKDIR, where the repo is copied


@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load((ROOT / "docker-compose.yml").read_text())


@pytest.fixture(scope="module")
def services(compose) -> dict:
    return compose["services"]


def _ddfsim_services(services):
    """The world and the agents: the clients of the router."""
    return {name: s for name, s in services.items() if name not in ("router", "credentials")}


def _host_path(service: dict, path: str) -> Path:
    """The repository file a path inside the container is, through the service's bind
    mounts (``./src:/dst[:ro]``), else through the image (the repo copied to WORKDIR)."""
    p = PurePosixPath(path)
    if not p.is_absolute():
        p = WORKDIR / p
    for vol in service.get("volumes", []):
        src, dst = vol.split(":")[:2]
        if p == PurePosixPath(dst) or PurePosixPath(dst) in p.parents:
            return (ROOT / src / p.relative_to(dst)).resolve()
    return ROOT / p.relative_to(WORKDIR)


def _opt(cmd: list[str], flag: str) -> str | None:
    return cmd[cmd.index(flag) + 1] if flag in cmd else None


def test_files_and_services_present(services):
    assert (ROOT / "Dockerfile").is_file()
    assert {"credentials", "router", "world"} <= set(services)
    assert any(name.startswith("agent") for name in services)


def test_commands_are_real_ddfsim_subcommands(services):
    parser = build_parser()
    for name, svc in services.items():
        cmd = [str(x) for x in svc["command"]]
        assert cmd[0] == "ddfsim", f"{name}: {cmd}"
        try:
            args = parser.parse_args(cmd[1:])
        except SystemExit as exc:  # argparse's way of refusing
            pytest.fail(f"{name}: ddfsim rejects {cmd[1:]} ({exc})")
        want = name if name in ("router", "credentials") else name.split("-")[0]
        assert args.command == want, name


def test_config_paths_exist(services):
    for name, svc in _ddfsim_services(services).items():
        cmd = [str(x) for x in svc["command"]]
        path = _host_path(svc, cmd[2])
        assert path.is_file(), f"{name}: {cmd[2]} -> {path} missing"
        cfgmod.load(path)  # and it is a valid config


def test_credentials_come_first_with_tls_for_the_router_and_reach_every_process(services):
    """``ddfsim credentials`` for the world's config and run id, with ``--tls router`` (the
    name clients reach the router by), into the volume every other service mounts at the
    path its ``--credentials`` names; each client holds its own process's file."""
    parser = build_parser()
    made = parser.parse_args([str(x) for x in services["credentials"]["command"]][1:])
    world = parser.parse_args([str(x) for x in services["world"]["command"]][1:])
    assert made.tls == "router" and made.pools is None
    assert (made.config, made.run_id) == (world.config, world.run_id)
    creds = PurePosixPath(str(made.out))
    volume = next(v for v in services["credentials"]["volumes"] if v.endswith(f":{creds}"))
    name = volume.split(":")[0]
    for svc_name, svc in services.items():
        if svc_name == "credentials":
            continue
        assert f"{name}:{creds}:ro" in svc["volumes"], svc_name
        dep = svc["depends_on"]["credentials"]
        assert dep == {"condition": "service_completed_successfully"}, svc_name
        args = parser.parse_args([str(x) for x in svc["command"]][1:])
        want = {"router": "router.json", "world": "world.json"}.get(
            svc_name, f"agent-{getattr(args, 'robot', None)}.json")
        assert args.credentials == Path(creds / want), svc_name


def test_topology_matches_processes_mode_of_default_config(services):
    """One world and agents covering every robot of default.yaml exactly once."""
    n = cfgmod.load(None).robots.count
    parser = build_parser()
    covered: list[int] = []
    worlds = 0
    configs = set()
    for svc in _ddfsim_services(services).values():
        args = parser.parse_args([str(x) for x in svc["command"]][1:])
        configs.add((args.config, tuple(args.set), args.seed, args.steps))
        if args.command == "world":
            worlds += 1
            run_id = args.run_id
        else:
            covered += [args.robot] if args.robot is not None else parse_robots(args.robots)
    assert worlds == 1
    assert sorted(covered) == list(range(n))
    assert len(configs) == 1, f"world and agents must load the same config: {configs}"
    for svc in _ddfsim_services(services).values():
        assert _opt([str(x) for x in svc["command"]], "--run-id") == run_id


def test_one_router_endpoint_for_all_clients(services):
    router = services["router"]
    rcmd = [str(x) for x in router["command"]]
    listen = _opt(rcmd, "--listen")
    assert listen is not None
    proto, port = listen.split("/")[0], listen.rsplit(":", 1)[1]
    assert proto == "tls", listen
    router_json5 = (ROOT / "launch_configs" / "zenoh" / "router.json5").read_text()
    assert re.search(r"multicast:\s*\{\s*enabled:\s*false", router_json5)
    endpoints = {_opt([str(x) for x in s["command"]], "--connect")
                 for s in _ddfsim_services(services).values()}
    assert endpoints == {f"{proto}/router:{port}"}
    for name, svc in _ddfsim_services(services).items():
        deps = svc.get("depends_on", [])
        assert "router" in deps, f"{name} does not depend on the router"


def test_image_pins_equal_installed_zenoh(services):
    installed = importlib.metadata.version("eclipse-zenoh")
    assert {s["image"] for s in services.values()} == {"ddfsim:latest"}
    pyproject = (ROOT / "pyproject.toml").read_text()
    assert f'"eclipse-zenoh=={installed}"' in pyproject  # what the ddfsim image installs


def test_dockerfile_builds_the_repo_where_compose_expects_it():
    text = (ROOT / "Dockerfile").read_text()
    assert re.search(r"^FROM python:3\.11", text, re.M)
    assert re.search(rf"^WORKDIR {WORKDIR}$", text, re.M)
    # Editable install: the code finds launch_configs/ next to its source, in WORKDIR.
    assert "pip install --no-deps -e ." in text
    assert re.search(r"^COPY launch_configs launch_configs$", text, re.M)
