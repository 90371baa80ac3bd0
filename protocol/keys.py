"""The registry of Zenoh key expressions of a run, with their expected rates.

One place names every key; nothing else in the project formats a key string by hand.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

ROOT = "vogs"
# Agent and run ids (a CAV's folder name such as "641", "-1" for a roadside unit): no '/', '*', '$', '#',
# '?', which Zenoh key expressions reserve. The messages check their ids against this one pattern.
ID_PATTERN = re.compile(r"^-?[A-Za-z0-9_.]{1,64}$")
ID_RULE = "1-64 letters, digits, '_', '.', with an optional leading '-'"


@dataclass(frozen=True)
class KeySpec:
    name: str  # the registry name
    template: str  # with {run}, {agent}, {src}, {dst} placeholders
    rate_hz: float | None  # expected publication rate per concrete key, None for event-driven
    message: str  # the message kind carried
    description: str


REGISTRY: dict[str, KeySpec] = {
    spec.name: spec
    for spec in (
        KeySpec("clock", "{root}/{run}/clock", 10.0, "Clock", "virtual-clock frame ticks from the launcher"),
        KeySpec("beacon", "{root}/{run}/beacon/{agent}", 10.0, "PoseBeacon", "pose, ROI and byte allowance"),
        KeySpec("tx", "{root}/{run}/tx/{src}/{dst}", 10.0, "GaussianPacket", "sender -> broker"),
        KeySpec("rx", "{root}/{run}/rx/{dst}/{src}", 10.0, "GaussianPacket", "broker -> receiver, when due"),
        KeySpec(
            "flush", "{root}/{run}/flush/{dst}", 10.0, "Flush", "every packet of a frame is delivered or lost"
        ),
        KeySpec("stats", "{root}/{run}/stats/{agent}", 10.0, "Stats", "per-frame counters of an agent"),
        KeySpec("alive", "{root}/{run}/alive/{agent}", None, "liveliness", "liveliness token of an agent"),
    )
}


def check_id(kind: str, value: str) -> str:
    if not isinstance(value, str) or not ID_PATTERN.match(value):
        raise ValueError(f"{kind} id {value!r} must be {ID_RULE}")
    return value


def key(name: str, *, run: str, agent: str = "", src: str = "", dst: str = "") -> str:
    """A concrete key expression, e.g. ``key("tx", run="r1", src="641", dst="650")``."""
    spec = REGISTRY[name]
    check_id("run", run)
    fields = {"root": ROOT, "run": run}
    for field, value in (("agent", agent), ("src", src), ("dst", dst)):
        if "{" + field + "}" in spec.template:
            fields[field] = check_id(field, value)
    return spec.template.format(**fields)


def wildcard(name: str, *, run: str, **fixed: str) -> str:
    """A key expression matching all keys of one kind in a run; named fields may be fixed."""
    spec = REGISTRY[name]
    check_id("run", run)
    fields = {"root": ROOT, "run": run, "agent": "*", "src": "*", "dst": "*"}
    fields.update({k: check_id(k, v) for k, v in fixed.items()})
    return spec.template.format(**fields)


def run_wildcard(run: str) -> str:
    """Every key of one run, e.g. ``vogs/r1/**``: the registry's common prefix followed by ``**``."""
    return f"{key('clock', run=run).rsplit('/', 1)[0]}/**"


def parse(name: str, key_expr: str) -> dict[str, str]:
    """Split a concrete key of kind ``name`` into its fields (run, agent / src, dst)."""
    spec = REGISTRY[name]
    pattern = re.escape(spec.template).replace(re.escape("{root}"), ROOT)
    for field in ("run", "agent", "src", "dst"):
        pattern = pattern.replace(re.escape("{" + field + "}"), f"(?P<{field}>[^/]+)")
    match = re.fullmatch(pattern, str(key_expr))
    if match is None:
        raise ValueError(f"key {key_expr!r} is not a {name} key ({spec.template})")
    return match.groupdict()


# A process's Zenoh login (usrpwd) names its identity and the run: "<identity>@vogs-<run>". '@' is in no id, so
# the router's access control (broker.zenoh_config.access_control) reads back whose keys a login may use.
LOGIN_SEPARATOR = "@"


def login_user(*, run: str, identity: str) -> str:
    """The Zenoh user of one identity (an agent, the launcher or the broker) in a run, e.g. ``641@vogs-r1``."""
    return f"{check_id('identity', identity)}{LOGIN_SEPARATOR}{ROOT}-{check_id('run', run)}"


def login_identity(user: str, *, run: str) -> str:
    """The identity a Zenoh user of ``run`` names; ValueError for a user of another run or another form."""
    identity, sep, rest = str(user).partition(LOGIN_SEPARATOR)
    if not sep or rest != f"{ROOT}-{run}" or not ID_PATTERN.match(identity):
        raise ValueError(f"Zenoh user {user!r} is not IDENTITY{LOGIN_SEPARATOR}{ROOT}-{run} "
                         f"(e.g. {login_user(run=run, identity='641')!r})")
    return identity
