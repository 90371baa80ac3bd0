"""The one Zenoh configuration helper every vogs-cp process uses.

Zenoh's own defaults listen on all interfaces and join UDP multicast scouting; nothing here may do
that by accident. ``make_config`` therefore starts from a safe base: routers and peers listen on
127.0.0.1 only, clients do not listen at all and connect to a router on 127.0.0.1, multicast and
gossip scouting are off and shared memory is off unless asked for. A user's JSON5 file
(``--zenoh-config``) is loaded first; ``--listen`` / ``--connect`` then override its endpoints.
Where the file sets endpoints or scouting explicitly, the file wins over the loopback defaults:
that is how a user spreads agents over several hosts through routers.

Zenoh's largest message is what a frame can need (``MAX_ZENOH_MESSAGE_BYTES``: the envelope's largest packet
and room for Zenoh's own framing) instead of its 1 GiB default (``transport/link/rx/max_message_size``, the
defragmentation buffer of each link): a longer message is dropped by the receiving Zenoh before any process
sees it, unless a ``--zenoh-config`` file sets that limit itself.

A router made with a users file (every run that logs in: one login per process) also gets an access control
list generated from the run's key layout (``access_control``): each login may publish, declare liveliness
tokens and subscribe only on its own identity's keys, and the router drops the rest before any process sees
it. A ``--zenoh-config`` file that sets ``access_control`` itself keeps its own.
"""

from __future__ import annotations

import argparse
import json
import logging
import socket
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import zenoh

from vogs_cp.errors import VogsCpError
from vogs_cp.protocol import keys
from vogs_cp.protocol.names import BROKER_ID, LAUNCHER_ID, MAX_MESSAGE_BYTES

log = logging.getLogger(__name__)

LOOPBACK = "127.0.0.1"
DEFAULT_ROUTER_PORT = 7447
MODES = ("router", "peer", "client")
# The largest message Zenoh reassembles (transport/link/rx/max_message_size, default 1 GiB): a packet of the
# envelope's largest size, with its key, attachment and Zenoh's framing (one 64 KiB batch is ample).
MAX_ZENOH_MESSAGE_BYTES = MAX_MESSAGE_BYTES + (64 << 10)


class ZenohConfigError(VogsCpError):
    """A Zenoh configuration flag, endpoint or file that cannot be used."""


def free_port(host: str = LOOPBACK) -> int:
    """A TCP port on ``host`` that nothing listens on right now (the OS picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((host, 0))
        return int(sock.getsockname()[1])


def loopback_endpoint(port: int) -> str:
    """The Zenoh TCP locator of ``port`` on 127.0.0.1, e.g. ``tcp/127.0.0.1:7447``."""
    if not 0 < int(port) < 65536:
        raise ZenohConfigError(f"port {port!r} is outside 1..65535")
    return f"tcp/{LOOPBACK}:{int(port)}"


def tcp_address(endpoint: str) -> tuple[str, int] | None:
    """(host, port) of a ``tcp/HOST:PORT`` endpoint; None for another protocol or a malformed one."""
    proto, _, address = str(endpoint).partition("/")
    host, _, port = address.split("#", 1)[0].rpartition(":")
    if proto != "tcp" or not host or not port.isdigit():
        return None
    return host.strip("[]"), int(port)


def wait_until_listening(endpoints: Sequence[str], *, timeout_s: float,
                         gave_up: Callable[[], str | None] = lambda: None) -> bool:
    """Wait until one of the TCP ``endpoints`` accepts a connection -> True; False when none has within
    ``timeout_s`` or ``gave_up()`` says why the wait is pointless (the router's process exited: its
    reason is raised as ZenohConfigError). Endpoints of other protocols are not probed (True at once).

    A run starts the router and its agents together: an agent imports its models while the router
    comes up, and opens its Zenoh session only once the router listens (a client session fails at
    once without one)."""
    addresses = [a for a in map(tcp_address, endpoints) if a is not None]
    if not addresses or len(addresses) < len(endpoints):
        return True
    deadline = time.monotonic() + timeout_s
    while True:
        for host, port in addresses:
            with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM) as sock:
                sock.settimeout(0.2)
                if sock.connect_ex((host, port)) == 0:
                    return True
        if (why := gave_up()) is not None:
            raise ZenohConfigError(why)
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.05)


def add_zenoh_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the shared ``--listen``, ``--connect``, ``--zenoh-config`` and ``--zenoh-shm`` flags."""
    group = parser.add_argument_group("zenoh")
    group.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help="Zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable; default: loopback only)",
    )
    group.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help=f"Zenoh endpoint of a router to connect to (repeatable; default for clients: "
        f"tcp/{LOOPBACK}:{DEFAULT_ROUTER_PORT})",
    )
    group.add_argument(
        "--zenoh-config",
        type=Path,
        metavar="FILE.json5",
        help="a Zenoh JSON5 configuration file, loaded first; --listen/--connect override its endpoints",
    )
    group.add_argument(
        "--zenoh-shm",
        action="store_true",
        help="enable Zenoh shared-memory transport (off by default)",
    )


def config_from_args(args: argparse.Namespace, *, mode: str) -> zenoh.Config:
    """``make_config`` fed from the flags that ``add_zenoh_arguments`` added."""
    return make_config(
        mode=mode,
        listen=getattr(args, "listen", None),
        connect=getattr(args, "connect", None),
        config_file=getattr(args, "zenoh_config", None),
        shm=bool(getattr(args, "zenoh_shm", False)),
    )


def make_config(
    *,
    mode: str,
    listen: Sequence[str] | None = None,
    connect: Sequence[str] | None = None,
    config_file: str | Path | None = None,
    shm: bool = False,
    auth: tuple[str, str] | None = None,
    users_file: str | Path | None = None,
    run: str | None = None,
) -> zenoh.Config:
    """A Zenoh config for one vogs-cp process.

    mode: "router" (the broker), "client" (agents, launcher, tests) or "peer".
    listen / connect: endpoints such as ``tcp/127.0.0.1:7447``; None keeps the file's or the
    loopback default (router: listen on tcp/127.0.0.1:7447; client: connect there, listen nowhere;
    peer: listen on an OS-chosen loopback port).
    config_file: a Zenoh JSON5 file loaded before anything else.
    shm: enable the shared-memory transport (which creates files under /dev/shm).
    auth: (user, password) this process presents (Zenoh's usrpwd authentication); users_file: for a router,
    the "user:password" lines it admits: a client without them cannot even connect. A router with a users file
    also gets the access control of ``run`` (required then) for the identities its users name, unless the
    config file sets ``access_control`` itself.
    """
    if mode not in MODES:
        raise ZenohConfigError(f"zenoh mode {mode!r} is not one of {', '.join(MODES)}")
    listen = _check_endpoints("--listen", listen)
    connect = _check_endpoints("--connect", connect)
    config = _load_file(config_file)
    defaults = zenoh.Config()

    _insert(config, "mode", mode)
    if listen is not None:
        _insert(config, "listen/endpoints", listen)
    elif not _set_by_file(config, defaults, "listen/endpoints"):
        _insert(config, "listen/endpoints", _default_listen(mode))
    if connect is not None:
        _insert(config, "connect/endpoints", connect)
    elif not _set_by_file(config, defaults, "connect/endpoints") and mode == "client":
        _insert(config, "connect/endpoints", [loopback_endpoint(DEFAULT_ROUTER_PORT)])
    for key in ("scouting/multicast/enabled", "scouting/gossip/enabled"):
        if not _set_by_file(config, defaults, key):
            _insert(config, key, False)
    _insert(config, "transport/shared_memory/enabled", bool(shm))
    if not _set_by_file(config, defaults, "transport/link/rx/max_message_size"):
        _insert(config, "transport/link/rx/max_message_size", MAX_ZENOH_MESSAGE_BYTES)
    if auth is not None:
        _insert(config, "transport/auth/usrpwd/user", auth[0])
        _insert(config, "transport/auth/usrpwd/password", auth[1])
    if users_file is not None:
        _insert(config, "transport/auth/usrpwd/dictionary_file", str(users_file))
        if mode == "router" and _set_by_file(config, defaults, "access_control"):
            log.warning("the Zenoh config file %s sets access_control: the run's own (each login publishes only on "
                        "its identity's keys) is not applied", config_file)
        elif mode == "router":
            if run is None:
                raise ZenohConfigError("a router with a users file needs its run id for the access control")
            _insert(config, "access_control", access_control(run, read_users(users_file, run=run)))
    return config


# --- access control: who may publish, declare tokens and subscribe on which keys --------------------------


def read_users(users_file: str | Path, *, run: str) -> dict[str, str]:
    """Zenoh user -> the identity it names (``keys.login_identity``), from a router's "user:password" file."""
    path = Path(users_file)
    try:
        lines = path.read_text().splitlines()
    except OSError as exc:
        raise ZenohConfigError(f"the router's users file {str(path)!r} cannot be read: {exc.strerror}") from None
    users: dict[str, str] = {}
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        user, sep, password = line.partition(":")
        if not sep or not user or not password:
            raise ZenohConfigError(f"{path}:{number}: not a USER:PASSWORD line")
        try:
            users[user] = keys.login_identity(user, run=run)
        except ValueError as exc:
            raise ZenohConfigError(f"{path}:{number}: {exc}: the router cannot tell which keys it may use") from None
    if not users:
        raise ZenohConfigError(f"the router's users file {str(path)!r} names no user")
    return users


def key_rights(run: str, identity: str) -> dict[str, list[str]]:
    """What one identity of ``run`` may do, as key expressions of ``protocol.keys``: ``publish`` (put),
    ``token`` (declare a liveliness token) and ``read`` (subscribe to, and be sent); every identity may watch
    the run's liveliness tokens (``alive/*``).

    An agent X publishes ``beacon/X``, ``tx/X/*`` and ``stats/X`` and holds ``alive/X``; it reads every beacon
    and Stats, the clock, and its own ``flush/X`` and ``rx/X/*``. The launcher publishes the ``clock`` and
    ``stats/launcher`` and holds ``alive/launcher``; it reads every Stats. The broker (the router itself; its
    login counts where it connects to another router) publishes ``rx``, ``flush`` and ``stats/broker``, holds
    ``alive/broker`` once it is subscribed, and reads ``tx``, beacons and Stats."""
    key, every = (lambda name, **f: keys.key(name, run=run, **f)), (lambda name, **f: keys.wildcard(name, run=run, **f))
    if identity == LAUNCHER_ID:
        return {"publish": [key("clock"), key("stats", agent=LAUNCHER_ID)],
                "token": [key("alive", agent=LAUNCHER_ID)], "read": [every("stats")]}
    if identity == BROKER_ID:
        return {"publish": [every("rx"), every("flush"), key("stats", agent=BROKER_ID)],
                "token": [key("alive", agent=BROKER_ID)],
                "read": [every("tx"), every("beacon"), every("stats")]}
    return {"publish": [key("beacon", agent=identity), every("tx", src=identity), key("stats", agent=identity)],
            "token": [key("alive", agent=identity)],
            "read": [every("beacon"), every("stats"), key("clock"), key("flush", dst=identity),
                     every("rx", dst=identity)]}


def access_control(run: str, users: Mapping[str, str]) -> dict:
    """Zenoh's ``access_control`` section for a router whose logins are ``users`` (user -> identity): default
    deny; each login may do what ``key_rights`` gives its identity, on ingress (what its client sends) and
    egress (what the router sends it), and nothing else: no put, delete, token, subscription or query elsewhere."""
    watch, everything = [keys.wildcard("alive", run=run)], [keys.run_wildcard(run)]
    rules, subjects, policies = [], [], []
    for user, identity in sorted(users.items()):
        rights = key_rights(run, identity)
        mine = [
            ("publish", ["put"], "ingress", rights["publish"]),
            # the subscriptions a publisher matches (the broker's is the whole run): a client's publisher that
            # is told of none stops sending (Zenoh's write-side filtering); it learns where readers are, no data
            ("hear of readers", ["declare_subscriber"], "egress", everything),
            ("subscribe", ["declare_subscriber"], "ingress", rights["read"]),
            ("receive", ["put"], "egress", rights["read"]),
            ("hold its token", ["liveliness_token"], "ingress", rights["token"]),
            ("watch tokens", ["declare_liveliness_subscriber", "liveliness_query"], "ingress", watch),
            ("see tokens", ["liveliness_token", "reply"], "egress", watch),
        ]
        ids = []
        for what, messages, flow, key_exprs in mine:
            if key_exprs:
                ids.append(f"{identity}: {what}")
                rules.append({"id": ids[-1], "messages": messages, "flows": [flow], "permission": "allow",
                              "key_exprs": list(key_exprs)})
        subjects.append({"id": identity, "usernames": [user]})
        policies.append({"id": identity, "rules": ids, "subjects": [identity]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def _default_listen(mode: str) -> list[str]:
    if mode == "router":
        return [loopback_endpoint(DEFAULT_ROUTER_PORT)]
    if mode == "peer":
        return [f"tcp/{LOOPBACK}:0"]
    return []  # a client never listens: nothing to bind, not even 0.0.0.0


def _check_endpoints(flag: str, endpoints: Sequence[str] | None) -> list[str] | None:
    if endpoints is None:
        return None
    if isinstance(endpoints, str):
        endpoints = [endpoints]
    checked = []
    for endpoint in endpoints:
        proto, sep, address = str(endpoint).partition("/")
        if not sep or not proto or not address:
            raise ZenohConfigError(
                f"{flag} endpoint {endpoint!r} is not PROTOCOL/ADDRESS, e.g. tcp/127.0.0.1:7447"
            )
        checked.append(str(endpoint))
    return checked


def _load_file(config_file: str | Path | None) -> zenoh.Config:
    if config_file is None:
        return zenoh.Config()
    path = Path(config_file)
    if not path.is_file():
        raise ZenohConfigError(f"zenoh config file {str(path)!r} does not exist")
    try:
        return zenoh.Config.from_file(str(path))
    except Exception as exc:  # zenoh raises its own ZError with the parser's message
        raise ZenohConfigError(f"zenoh config file {str(path)!r} is not valid: {exc}") from exc


def _set_by_file(config: zenoh.Config, defaults: zenoh.Config, key: str) -> bool:
    """Whether the loaded file changed ``key`` away from Zenoh's built-in default."""
    return json.loads(config.get_json(key)) != json.loads(defaults.get_json(key))


def _insert(config: zenoh.Config, key: str, value: object) -> None:
    try:
        config.insert_json5(key, json.dumps(value))
    except Exception as exc:  # zenoh validates endpoints and values itself
        raise ZenohConfigError(f"zenoh config {key} = {value!r} is rejected: {exc}") from exc
