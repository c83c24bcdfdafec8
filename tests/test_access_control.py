"""Access control of a run's mesh (issue 31, item 2): per-run credentials and the router's
ACL (common/credentials.py), against real Zenoh sessions. An outsider without credentials
cannot open a session (so cannot read, publish, stop or fake a join); robot 2's credentials
cannot publish as robot 3, read robot 3's inputs, publish inputs or a control, or hold robot
3's token; what robot 2 may do still works."""

from __future__ import annotations

import json
import stat
import time

import pytest
import zenoh

from common import credentials, keys
from common.transport import ZenohBus, zenoh_client_config, zenoh_router_config

RUN = "acl1"


@pytest.fixture(scope="module")
def mesh(tmp_path_factory):
    folder = credentials.write(tmp_path_factory.mktemp("cred") / "credentials", RUN,
                               [[0, 1], [2], [3]])
    router = zenoh.open(zenoh_router_config(
        "tcp/127.0.0.1:0", auth=credentials.load_router(folder / "router.json")))
    loc = [str(x) for x in router.info.locators() if str(x).startswith("tcp/127.0.0.1")] \
        if hasattr(router.info, "locators") else []
    if not loc:  # zenoh 1.10 Python: the admin space names the bound port
        from ddfsim.cmd_router import bound_endpoint
        loc = [bound_endpoint(router, "tcp/127.0.0.1:0")]
    endpoint = loc[0]

    def bus(name: str | None) -> ZenohBus:
        auth = None
        if name is not None:
            ident = credentials.load_identity(folder / f"{name}.json")
            auth = (ident.user, ident.password)
        return ZenohBus.connect(endpoint, connect_timeout_ms=1500, auth=auth)

    buses: list[ZenohBus] = []

    def opened(name):
        b = bus(name)
        buses.append(b)
        return b

    yield folder, endpoint, opened
    for b in buses:
        b.close()
    router.close()


def _settle() -> None:
    time.sleep(0.4)


def test_files_are_private_and_name_each_process(mesh):
    folder, _, _ = mesh
    assert stat.S_IMODE(folder.stat().st_mode) == 0o700
    names = sorted(p.name for p in folder.iterdir())
    assert names == ["agent-2.json", "agent-3.json", "dictionary.txt", "pool-0-1.json",
                     "router.json", "world.json"]
    for p in folder.iterdir():
        assert stat.S_IMODE(p.stat().st_mode) == 0o600, p
    assert json.loads((folder / "pool-0-1.json").read_text())["robots"] == [0, 1]


def test_rewriting_never_keeps_a_looser_mode(tmp_path):
    """Credentials written over files a user left readable (0644) and a folder left open
    (0755) come out 0600 / 0700, written through fresh 0600 temporary files and a rename
    (an existing file's mode never applies to the new secret), none left behind."""
    folder = tmp_path / "c"
    folder.mkdir(mode=0o755)
    (folder / "world.json").write_text("{}")
    (folder / "world.json").chmod(0o644)
    credentials.write(folder, RUN, [[0]])
    assert stat.S_IMODE(folder.stat().st_mode) == 0o700
    assert stat.S_IMODE((folder / "world.json").stat().st_mode) == 0o600
    assert credentials.load_identity(folder / "world.json").user == "world"
    assert not [p for p in folder.iterdir() if p.name.endswith(".tmp")]


def test_the_launcher_names_a_credentials_folder_it_cannot_write(tmp_path):
    from e2e_util import LIGHT, launcher

    from ddfsim.launcher import LaunchError

    la = launcher(tmp_path, "pool", LIGHT, steps=5)
    la.out.mkdir(parents=True)
    (la.out / "credentials").write_text("a file, not a folder")
    with pytest.raises(LaunchError, match=r"credentials: cannot write the run's credentials"):
        la.start()
    assert la.children == []  # nothing was started


def test_the_routers_admin_space_is_closed_to_clients(mesh):
    """An agent's session asks the admin space (``@/**``): the router answers nothing (the
    ACL's default deny); only the client's own session may reply about itself."""
    _, _, opened = mesh
    r2 = opened("agent-2")
    own = str(r2.session.info.zid())
    keys_seen = [str(rep.ok.key_expr) for rep in r2.session.get("@/**", timeout=1.5)
                 if rep.ok is not None]
    assert all(own in k for k in keys_seen), keys_seen


def test_an_outsider_cannot_open_a_session(mesh):
    _, endpoint, _ = mesh
    with pytest.raises(zenoh.ZError):
        ZenohBus(zenoh_client_config(endpoint, connect_timeout_ms=1500))
    with pytest.raises(zenoh.ZError):  # a real user with a wrong password
        ZenohBus(zenoh_client_config(endpoint, connect_timeout_ms=1500,
                                     auth=("agent-2", "not-the-password")))


def test_robot_2_acts_only_as_robot_2(mesh):
    _, _, opened = mesh
    world, r2, r3 = opened("world"), opened("agent-2"), opened("agent-3")
    outs = world.subscribe(keys.out_wildcard(RUN))
    alive = world.liveliness(keys.alive_wildcard(RUN))
    r3_in = r3.subscribe(keys.in_key(RUN, 3))
    r3_control = r3.subscribe(keys.control_key(RUN))
    r2_spy = r2.subscribe(keys.in_key(RUN, 3))  # robot 3's inputs: never delivered
    r2_in = r2.subscribe(keys.in_key(RUN, 2))
    r2.declare_token(keys.alive_key(RUN, 3))  # a fake join of robot 3
    r2.declare_token(keys.alive_key(RUN, 2))
    _settle()
    r2.publish(keys.out_key(RUN, 2), b"own")
    r2.publish(keys.out_key(RUN, 3), b"forged")  # as robot 3
    r2.publish(keys.in_key(RUN, 3), b"forged input")  # as the world
    r2.publish(keys.control_key(RUN), b"forged stop")
    world.publish(keys.in_key(RUN, 3), b"input 3")
    world.publish(keys.in_key(RUN, 2), b"input 2")
    world.publish(keys.control_key(RUN), b"stop")
    _settle()
    assert outs.drain() == [(keys.out_key(RUN, 2), b"own")]
    assert r3_in.drain() == [(keys.in_key(RUN, 3), b"input 3")]
    assert r3_control.drain() == [(keys.control_key(RUN), b"stop")]
    # Robot 3's input from the world never reaches robot 2 (its own forged put reaches only
    # its own session's subscriber, locally: Zenoh delivers a session's puts to itself).
    assert r2_spy.drain() == [(keys.in_key(RUN, 3), b"forged input")]
    assert r2_in.drain() == [(keys.in_key(RUN, 2), b"input 2")]
    assert {k for k, up in alive.drain() if up} == {keys.alive_key(RUN, 2)}


def test_an_agent_sees_the_worlds_token(mesh):
    _, _, opened = mesh
    world, pool = opened("world"), opened("pool-0-1")
    watch = pool.liveliness(keys.world_key(RUN))
    tok = world.declare_token(keys.world_key(RUN))
    _settle()
    tok.undeclare()
    _settle()
    assert [up for _, up in watch.drain()] == [True, False]


@pytest.mark.slow
def test_a_run_with_acl_gives_the_same_estimates_and_refuses_an_outsider(tmp_path):
    """A launched run (pool mode, 100 steps of the light default.yaml; access control is the
    launcher's default): every process
    joins with its own credentials, final_estimates.json is byte-identical to the memory
    run's, and a client without credentials cannot open a session on the run's router."""
    from e2e_util import LIGHT, launcher, memory_run

    la = launcher(tmp_path, "pool", LIGHT, steps=100)
    assert la.acl
    try:
        la.start()
        with pytest.raises(zenoh.ZError):
            ZenohBus(zenoh_client_config(la.endpoint, connect_timeout_ms=1500))
        summary = la.wait()
    finally:
        la.stop()
    assert summary["dead_robots"] == [] and summary["messages_rejected"] == 0
    assert stat.S_IMODE((la.out / "credentials" / "world.json").stat().st_mode) == 0o600
    assert (la.out / "final_estimates.json").read_bytes() == (
        memory_run() / "final_estimates.json").read_bytes()
