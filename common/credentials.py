"""Per-run credentials and the router's access control list (ACL) of a ddfsim run.

Every process of a run gets its own Zenoh user and password; the router accepts only the
users of its dictionary and enforces, by user:

- the world (``world``): everything under ``ddf/{run}/``;
- an agent process (``agent-3``, or ``pool-0-2`` for a pool), for each of its robots: put
  on its ``out`` and ``report`` keys, subscribe to its ``in`` key and to ``control``, hold
  its ``alive`` token and watch the world's token; and receive exactly those;
- anyone else: nothing (the router's default is deny, which also closes its admin space to
  clients). A client without a user of the dictionary cannot even open a session.

So robot 2's credentials cannot publish as robot 3, read robot 3's inputs, stop the run
(``control`` is the world's) or fake robot 3's join. Passwords are 32 random bytes from the
operating system (``secrets``), not from the run's seed: they guard the run, they never
enter an estimate.

Files (:func:`write`, each mode 0600 in a folder of mode 0700): ``router.json`` (the
router's own user, its dictionary file and the ACL), ``dictionary.txt`` (``user:password``
lines), ``world.json`` and one ``agent-*.json`` / ``pool-*.json`` per agent process
(``{"user", "password", "robots"}``). With ``tls_hosts``, also ``tls/`` (common/tls.py:
the run's CA certificate, the router's certificate and key for those hosts, one client
certificate and key per process) and a ``"tls"`` entry in each JSON file naming its files,
relative to the JSON file's folder. Pure module (the standard library and common/tls.py).
"""

from __future__ import annotations

import json
import os
import secrets
from dataclasses import dataclass
from pathlib import Path

from common import keys
from common.atomic import FileTooLarge, read_capped

# Zenoh 1.10's ACL message kinds (zenoh-config AclMessage).
ALL_MESSAGES = ("put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
                "liveliness_token", "declare_liveliness_subscriber", "liveliness_query")
MAX_CREDENTIAL_BYTES = 1 << 16


class CredentialsError(ValueError):
    """A credentials file that is missing, unreadable or not one ddfsim wrote (named)."""


@dataclass(frozen=True)
class TlsFiles:
    """A process's mTLS files (absolute paths): the run's CA certificate, its own
    certificate and private key (PEM)."""

    ca: str
    cert: str
    key: str


@dataclass(frozen=True)
class Identity:
    """One process's Zenoh user: ``robots`` None for the world, else the agent's robots;
    ``tls`` its mTLS files, when the credentials were made with TLS."""

    user: str
    password: str
    robots: tuple[int, ...] | None = None
    tls: TlsFiles | None = None

    @property
    def file_name(self) -> str:
        return f"{self.user}.json"


def group_user(robots: list[int] | tuple[int, ...]) -> str:
    """``agent-3`` for one robot, ``pool-0-2`` (first-last) for a pool of several."""
    rs = sorted(int(r) for r in robots)
    return f"agent-{rs[0]}" if len(rs) == 1 else f"pool-{rs[0]}-{rs[-1]}"


def make(groups: list[list[int]]) -> tuple[Identity, Identity, list[Identity]]:
    """``(router, world, agents)``: fresh identities, one agent identity per group of
    robots (a process); groups must not share a robot."""
    seen: set[int] = set()
    agents = []
    for g in groups:
        if not g or seen & set(g):
            raise ValueError(f"groups: {groups!r} must be non-empty and disjoint")
        seen |= set(g)
        agents.append(Identity(group_user(g), secrets.token_urlsafe(32),
                               tuple(sorted(int(r) for r in g))))
    if len({a.user for a in agents}) != len(agents):
        raise ValueError(f"groups: {groups!r} give two processes one user name")
    return (Identity("router", secrets.token_urlsafe(32)),
            Identity("world", secrets.token_urlsafe(32)), agents)


def acl(run: str, world: Identity, agents: list[Identity]) -> dict:
    """The router's ``access_control`` block (zenoh 1.10 schema) for run ``run``."""
    p = f"{keys.PREFIX}/{keys.check_run(run)}"
    rules = [{"id": "world", "permission": "allow", "messages": list(ALL_MESSAGES),
              "key_exprs": [f"{p}/**"]}]
    subjects = [{"id": "world", "usernames": [world.user]}]
    policies = [{"rules": ["world"], "subjects": ["world"]}]
    for a in agents:
        rs = a.robots or ()
        own = [f"{a.user}-{x}" for x in ("put", "sub", "token", "watch", "receive", "see")]
        rules += [
            {"id": own[0], "permission": "allow", "flows": ["ingress"], "messages": ["put"],
             "key_exprs": [k for r in rs for k in (keys.out_key(run, r),
                                                   keys.report_key(run, r))]},
            {"id": own[1], "permission": "allow", "flows": ["ingress"],
             "messages": ["declare_subscriber"],
             "key_exprs": [keys.in_key(run, r) for r in rs] + [keys.control_key(run)]},
            {"id": own[2], "permission": "allow", "flows": ["ingress"],
             "messages": ["liveliness_token"],
             "key_exprs": [keys.alive_key(run, r) for r in rs]},
            {"id": own[3], "permission": "allow", "flows": ["ingress"],
             "messages": ["declare_liveliness_subscriber"], "key_exprs": [keys.world_key(run)]},
            # What reaches it: its inputs, the control, the world's token.
            {"id": own[4], "permission": "allow", "flows": ["egress"], "messages": ["put"],
             "key_exprs": [keys.in_key(run, r) for r in rs] + [keys.control_key(run)]},
            {"id": own[5], "permission": "allow", "flows": ["egress"],
             "messages": ["liveliness_token"], "key_exprs": [keys.world_key(run)]},
        ]
        subjects.append({"id": a.user, "usernames": [a.user]})
        policies.append({"rules": own, "subjects": [a.user]})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}


def _write_private(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` readable by its owner alone, at no moment otherwise: a
    fresh temporary file (``O_EXCL``, no symlink followed, mode 0600 from the start), then
    a rename over ``path`` (an existing file's looser mode never applies to the secret)."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o600)
    try:
        with os.fdopen(fd, "w") as f:
            os.fchmod(f.fileno(), 0o600)  # whatever the umask
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _tls_entry(name: str) -> dict[str, str]:
    return {"ca": "tls/ca.pem", "cert": f"tls/{name}.pem", "key": f"tls/{name}.key"}


def write(folder: str | Path, run: str, groups: list[list[int]],
          tls_hosts: list[str] | None = None) -> Path:
    """Make fresh credentials for run ``run`` with agent processes ``groups`` and write
    them to ``folder`` (created mode 0700); returns the folder. ``tls_hosts``: also the
    run's mTLS certificates, the router's valid for these host names or addresses
    (ValueError for a malformed one)."""
    folder = Path(folder)
    if folder.is_symlink():
        raise OSError(f"{folder}: a symlink; credentials go to a real folder")
    router, world, agents = make(groups)
    pems = None
    if tls_hosts is not None:
        from common import tls

        pems = tls.make(run, tls_hosts, [i.user for i in (world, *agents)])
    folder.mkdir(mode=0o700, parents=True, exist_ok=True)
    os.chmod(folder, 0o700)
    if pems is not None:
        (folder / "tls").mkdir(mode=0o700, exist_ok=True)
        os.chmod(folder / "tls", 0o700)
        for name, data in pems.items():
            _write_private(folder / "tls" / name, data.decode())
    dictionary = folder / "dictionary.txt"
    _write_private(dictionary, "".join(f"{i.user}:{i.password}\n" for i in (world, *agents)))
    router_doc = {
        "user": router.user, "password": router.password,
        "dictionary_file": str(dictionary.resolve()), "access_control": acl(run, world, agents),
    }
    if pems is not None:
        router_doc["tls"] = _tls_entry("router")
    _write_private(folder / "router.json", json.dumps(router_doc, indent=1))
    for ident in (world, *agents):
        doc = {"user": ident.user, "password": ident.password,
               "robots": None if ident.robots is None else list(ident.robots)}
        if pems is not None:
            doc["tls"] = _tls_entry(ident.user)
        _write_private(folder / ident.file_name, json.dumps(doc))
    return folder


def _tls_files(path: Path, doc: dict) -> TlsFiles | None:
    """The ``tls`` entry of a credentials file: each a relative path inside its folder
    (never absolute, never ``..``: a credentials file cannot point a process at another
    file), resolved against it; CredentialsError naming what is wrong."""
    entry = doc.get("tls")
    if entry is None:
        return None
    if not isinstance(entry, dict) or set(entry) != {"ca", "cert", "key"}:
        raise CredentialsError(f"{path}: tls: expected ca, cert and key")
    out = {}
    for k, rel in entry.items():
        if not isinstance(rel, str) or not rel or Path(rel).is_absolute() or ".." in Path(
                rel).parts:
            raise CredentialsError(f"{path}: tls.{k}: {rel!r} is not a path inside "
                                   f"{path.parent}")
        full = path.parent / rel
        if not full.is_file():
            raise CredentialsError(f"{path}: tls.{k}: {full} does not exist")
        out[k] = str(full.resolve())
    return TlsFiles(**out)


def _read(path: str | Path) -> dict:
    path = Path(path)
    try:
        data = read_capped(path, MAX_CREDENTIAL_BYTES)
    except OSError as exc:
        raise CredentialsError(f"{path}: cannot read credentials: {exc.strerror}") from None
    except FileTooLarge:
        raise CredentialsError(f"{path}: larger than {MAX_CREDENTIAL_BYTES} bytes") from None
    try:
        doc = json.loads(data)
    except (ValueError, UnicodeDecodeError):
        raise CredentialsError(f"{path}: not a JSON credentials file") from None
    if not isinstance(doc, dict) or not all(isinstance(doc.get(k), str) and doc[k]
                                            for k in ("user", "password")):
        raise CredentialsError(f"{path}: needs a non-empty user and password")
    return doc


def load_identity(path: str | Path) -> Identity:
    """A world or agent credentials file written by :func:`write`."""
    doc = _read(path)
    robots = doc.get("robots")
    if robots is not None and not (isinstance(robots, list) and robots and all(
            isinstance(r, int) and not isinstance(r, bool) for r in robots)):
        raise CredentialsError(f"{path}: robots: expected null or a list of robot ids")
    return Identity(doc["user"], doc["password"], None if robots is None else tuple(robots),
                    _tls_files(Path(path), doc))


def auth_for(path: str | Path, robots: list[int] | None) -> tuple[str, str]:
    """``(user, password)`` of the credentials file ``path`` for the world (``robots``
    None) or for an agent process running exactly ``robots``; CredentialsError naming the
    file when it is another process's."""
    ident = identity_for(path, robots)
    return ident.user, ident.password


def identity_for(path: str | Path, robots: list[int] | None) -> Identity:
    """:func:`auth_for`, the whole identity (with its TLS files, if any)."""
    ident = load_identity(path)
    if robots is None and ident.robots is not None:
        raise CredentialsError(f"{path}: an agent's, not the world's")
    if robots is not None and (ident.robots is None or sorted(ident.robots) != sorted(robots)):
        raise CredentialsError(f"{path}: they are for robots {ident.robots}, this process "
                               f"runs {sorted(robots)}")
    return ident


def load_router(path: str | Path) -> dict:
    """The router's credentials file (``router.json``): user, password, dictionary file and
    access_control block, checked for their types."""
    doc = _read(path)
    if not isinstance(doc.get("dictionary_file"), str) or not isinstance(
            doc.get("access_control"), dict):
        raise CredentialsError(f"{path}: needs dictionary_file and access_control")
    doc["tls"] = _tls_files(Path(path), doc)
    return doc
