"""The router's access control (broker.zenoh_config.access_control): an insider logged in as one agent cannot
publish on another's keys, on rx, flush or the clock, nor declare another agent's liveliness token, nor
listen to the tx traffic; the router drops all of it, and what the login may do still flows."""

from __future__ import annotations

import json
import time

import pytest
import zenoh

from vogs_cp import protocol
from vogs_cp.agents.runtime.session import Bus, Event
from vogs_cp.broker.zenoh_config import (
    ZenohConfigError,
    access_control,
    free_port,
    loopback_endpoint,
    make_config,
    read_users,
)
from vogs_cp.protocol import keys

RUN = "r77acl"
EGO, SENDER, DEAD = "493", "941", "1261"
IDENTITIES = (EGO, SENDER, DEAD, protocol.LAUNCHER_ID, protocol.BROKER_ID)


def _users_file(tmp_path) -> tuple:
    logins = {i: (keys.login_user(run=RUN, identity=i), f"pw-{i}") for i in IDENTITIES}
    path = tmp_path / "zenoh-users.txt"
    path.write_text("".join(f"{user}:{password}\n" for user, password in logins.values()))
    return path, logins


class _Router:
    """The broker's router session (its access control from the users file), with the broker's subscribers."""

    def __init__(self, users, endpoint: str) -> None:
        self.session = zenoh.open(make_config(mode="router", listen=[endpoint], users_file=users, run=RUN))
        self.data: list[str] = []
        self.tokens: list[tuple[str, bool]] = []
        prefix = keys.key("clock", run=RUN).rsplit("/", 1)[0]
        self._subs = [
            self.session.declare_subscriber(f"{prefix}/**", lambda s: self.data.append(str(s.key_expr)),
                                            allowed_origin=zenoh.Locality.REMOTE),
            self.session.liveliness().declare_subscriber(
                keys.wildcard("alive", run=RUN),
                lambda s: self.tokens.append((str(s.key_expr), s.kind == zenoh.SampleKind.PUT)), history=True),
        ]

    def put(self, name: str, **fields: str) -> None:
        self.session.put(keys.key(name, run=RUN, **fields), b"genuine",
                         congestion_control=zenoh.CongestionControl.BLOCK)

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        self.session.close()


def _bus(endpoint: str, login: tuple[str, str]) -> Bus:
    return Bus(make_config(mode="client", connect=[endpoint], auth=login), run=RUN)


def _drain(bus: Bus, seconds: float = 0.3) -> list[Event]:
    events, deadline = [], time.monotonic() + seconds
    while (left := deadline - time.monotonic()) > 0:
        if (event := bus.next_event(left)) is not None:
            events.append(event)
    return events


def _wait_for(bus: Bus, seen: list[Event], predicate, what: str, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not any(predicate(e) for e in seen):
        assert time.monotonic() < deadline, f"{what} never came: {[(e.kind, e.key) for e in seen]}"
        if (event := bus.next_event(0.1)) is not None:
            seen.append(event)


@pytest.fixture()
def run(tmp_path, zenoh_shm_guard):
    users, logins = _users_file(tmp_path)
    endpoint = loopback_endpoint(free_port())
    router = _Router(users, endpoint)
    opened = []

    def login(identity: str) -> Bus:
        opened.append(_bus(endpoint, logins[identity]))
        return opened[-1]

    try:
        yield router, login
    finally:
        for bus in reversed(opened):
            bus.close()
        router.close()


def test_an_insider_with_one_agents_login_cannot_publish_on_other_keys_and_the_router_drops_it(run):
    router, login = run
    ego, launcher, insider = login(EGO), login(protocol.LAUNCHER_ID), login(SENDER)
    ego.subscribe("beacon"), ego.subscribe("clock"), ego.subscribe("flush", dst=EGO), ego.subscribe("rx", dst=EGO)
    ego.subscribe("stats")
    launcher.subscribe("stats")
    for bus in (ego, launcher):
        bus.watch_alive()
    ego.declare_alive(EGO)
    dead = login(DEAD)
    dead.declare_alive(DEAD)  # a sender that leaves: its token goes with its session
    _wait_for(launcher, seen := [], lambda e: e.kind == "alive" and e.key.endswith(f"/{DEAD}") and e.joined,
              "the dead sender's token")
    dead.close()
    _wait_for(launcher, seen, lambda e: e.kind == "alive" and e.key.endswith(f"/{DEAD}") and not e.joined,
              "the dead sender's departure")
    _wait_for(ego, [], lambda e: e.kind == "alive" and e.key.endswith(f"/{DEAD}") and not e.joined,
              "the dead sender's departure at the ego")
    _drain(ego), _drain(launcher)  # from here on, only what follows the forgeries

    forged = [("rx", {"dst": EGO, "src": SENDER}), ("flush", {"dst": EGO}), ("beacon", {"agent": EGO}),
              ("stats", {"agent": EGO}), ("stats", {"agent": protocol.BROKER_ID}),
              ("stats", {"agent": protocol.LAUNCHER_ID}), ("clock", {}), ("tx", {"src": EGO, "dst": SENDER})]
    for name, fields in forged:
        insider.put(name, b"forged", **fields)
    insider.declare_alive(EGO)  # a duplicate of a live agent's token
    insider.declare_alive(DEAD)  # a dead sender brought back to life
    insider.declare_alive("2000")  # an agent of no one's login
    # what the login may do, put after the forgeries on the same link: once it is in, so would they be
    insider.put("beacon", b"own", agent=SENDER)
    insider.put("stats", b"own", agent=SENDER)
    insider.put("tx", b"own", src=SENDER, dst=EGO)
    insider.declare_alive(SENDER)
    seen = []
    _wait_for(ego, seen, lambda e: e.kind == "beacon" and e.key == keys.key("beacon", run=RUN, agent=SENDER),
              "the insider's own beacon")
    _wait_for(ego, seen, lambda e: e.kind == "alive" and e.key.endswith(f"/{SENDER}") and e.joined,
              "the insider's own token")
    _wait_for(launcher, heard := [], lambda e: e.kind == "stats" and e.payload == b"own", "the insider's Stats")
    time.sleep(0.5)  # the publishers have heard where their readers are: a second round must still flow
    insider.put("beacon", b"own again", agent=SENDER)
    insider.put("stats", b"own again", agent=SENDER)
    _wait_for(launcher, heard, lambda e: e.kind == "stats" and e.payload == b"own again", "the insider's second Stats")
    time.sleep(0.3)
    seen += _drain(ego)
    heard += _drain(launcher)

    # beacon and Stats at the ego, Stats at the launcher, twice: nothing forged
    assert [e.payload for e in seen + heard if e.kind != "alive"] == [b"own"] * 2 + [b"own again"] * 2 + [b"own"] + \
        [b"own again"]
    tokens = {(e.key, e.joined) for e in seen + heard if e.kind == "alive"}
    for agent in (DEAD, "2000"):
        assert (keys.key("alive", run=RUN, agent=agent), True) not in tokens, agent
    assert keys.key("tx", run=RUN, src=SENDER, dst=EGO) in router.data  # the broker hears its own tx
    assert [k for k in router.data if k != keys.key("tx", run=RUN, src=SENDER, dst=EGO)] == \
        [keys.key("beacon", run=RUN, agent=SENDER), keys.key("stats", run=RUN, agent=SENDER)] * 2
    alive_at_router = {k for k, joined in router.tokens if joined}
    assert alive_at_router == {keys.key("alive", run=RUN, agent=a) for a in (EGO, SENDER, DEAD)}
    assert router.tokens[-1] == (keys.key("alive", run=RUN, agent=SENDER), True)  # DEAD came only once, then went
    ego.close()  # the ego's token goes: the insider's duplicate does not keep it alive
    _wait_for(launcher, heard, lambda e: e.kind == "alive" and e.key.endswith(f"/{EGO}") and not e.joined,
              "the ego's departure")


def test_an_insider_cannot_listen_to_the_tx_traffic_or_another_receivers_deliveries(run):
    router, login = run
    insider = login(SENDER)
    for name, fields in (("tx", {}), ("rx", {"dst": EGO}), ("flush", {"dst": EGO}), ("rx", {"dst": SENDER}),
                         ("flush", {"dst": SENDER})):
        insider.subscribe(name, **fields)
    ego = login(EGO)
    time.sleep(0.5)  # the subscriptions reach the router
    ego.put("tx", b"ego's packet", src=EGO, dst=SENDER)
    router.put("rx", dst=EGO, src="1261")
    router.put("flush", dst=EGO)
    router.put("rx", dst=SENDER, src=EGO)  # what the insider's own login receives
    router.put("flush", dst=SENDER)
    got = []
    _wait_for(insider, got, lambda e: e.kind == "flush", "the insider's own flush")
    got += _drain(insider)
    assert sorted(e.key for e in got) == [keys.key("flush", run=RUN, dst=SENDER),
                                          keys.key("rx", run=RUN, dst=SENDER, src=EGO)]


def test_the_access_control_is_generated_from_the_key_layout_and_zenoh_accepts_it(tmp_path):
    users, logins = _users_file(tmp_path)
    assert read_users(users, run=RUN) == {user: identity for identity, (user, _) in logins.items()}
    acl = access_control(RUN, read_users(users, run=RUN))
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    rules = {r["id"]: r for r in acl["rules"]}
    assert rules[f"{EGO}: publish"]["key_exprs"] == [f"vogs/{RUN}/beacon/{EGO}", f"vogs/{RUN}/tx/{EGO}/*",
                                                    f"vogs/{RUN}/stats/{EGO}"]
    assert rules[f"{EGO}: hold its token"]["key_exprs"] == [f"vogs/{RUN}/alive/{EGO}"]
    assert rules["launcher: publish"]["key_exprs"] == [f"vogs/{RUN}/clock", f"vogs/{RUN}/stats/launcher"]
    assert rules["broker: publish"]["key_exprs"] == [f"vogs/{RUN}/rx/*/*", f"vogs/{RUN}/flush/*",
                                                     f"vogs/{RUN}/stats/broker"]
    publishers = {rid.split(":")[0] for rid, r in rules.items() if r["flows"] == ["ingress"] and r["messages"] == ["put"]
                  and any("/rx/" in k or "/flush/" in k for k in r["key_exprs"])}
    assert publishers == {protocol.BROKER_ID}
    policies = {p["id"]: p for p in acl["policies"]}
    assert all(rid.startswith(f"{identity}: ") for identity, p in policies.items() for rid in p["rules"])
    config = make_config(mode="router", users_file=users, run=RUN)
    stored = json.loads(config.get_json("access_control"))  # Zenoh's parsed form: every optional field filled in
    assert (stored["enabled"], stored["default_permission"]) == (True, "deny")
    assert [(r["id"], r["key_exprs"]) for r in stored["rules"]] == [(r["id"], r["key_exprs"]) for r in acl["rules"]]
    assert [(s["id"], s["usernames"]) for s in stored["subjects"]] == [(s["id"], s["usernames"]) for s in acl["subjects"]]


def test_no_access_control_without_a_users_file_and_a_users_file_of_another_form_is_refused(tmp_path):
    assert json.loads(make_config(mode="router").get_json("access_control/enabled")) is False
    other = tmp_path / "users.txt"
    other.write_text(f"vogs-{RUN}:secret\n")  # the one login every process shared before
    with pytest.raises(ZenohConfigError, match=rf"users.txt:1: Zenoh user 'vogs-{RUN}' is not IDENTITY@vogs-{RUN}"):
        make_config(mode="router", users_file=other, run=RUN)
    other.write_text(f"{keys.login_user(run='r2other', identity=EGO)}:secret\n")
    with pytest.raises(ZenohConfigError, match="is not IDENTITY@vogs-"):
        make_config(mode="router", users_file=other, run=RUN)
    with pytest.raises(ZenohConfigError, match="needs its run id"):
        make_config(mode="router", users_file=_users_file(tmp_path)[0])
    with pytest.raises(ZenohConfigError, match="cannot be read"):
        make_config(mode="router", users_file=tmp_path / "missing.txt", run=RUN)
    assert json.loads(make_config(mode="client", users_file=other, run=RUN).get_json("access_control/enabled")) is False


def test_a_zenoh_config_file_that_sets_access_control_keeps_its_own(tmp_path, caplog):
    users, _ = _users_file(tmp_path)
    own = tmp_path / "z.json5"
    own.write_text('{ access_control: { enabled: true, default_permission: "allow", rules: [], subjects: [], '
                   'policies: [] } }\n')
    config = make_config(mode="router", users_file=users, run=RUN, config_file=own)
    assert json.loads(config.get_json("access_control/default_permission")) == "allow"
    assert json.loads(config.get_json("access_control/rules")) == []  # none of ours
    assert "sets access_control: the run's own" in caplog.text


def test_the_launcher_gives_every_process_a_login_of_its_own(tmp_path, monkeypatch):
    from vogs_cp.agents.launch.launcher import SECRETS_PARENT_ENV, RunSecrets

    monkeypatch.setenv(SECRETS_PARENT_ENV, str(tmp_path))
    (tmp_path / "out").mkdir()
    secrets = RunSecrets.create(tmp_path / "out", RUN, (EGO, SENDER))
    try:
        users = read_users(secrets.zenoh_users, run=RUN)
        assert sorted(users.values()) == sorted((EGO, SENDER, protocol.LAUNCHER_ID, protocol.BROKER_ID))
        assert {c.zenoh_user: i for i, c in secrets.credentials.items()} == users
        assert len({c.zenoh_password for c in secrets.credentials.values()}) == 4  # no two share a password
    finally:
        secrets.remove()
