"""A real `vogs-cp broker` with the run's logins: every login its router refuses is in its log, and counted
among the broker's drops (``login/<reason>``, in its Stats and so in the run's summary)."""

from __future__ import annotations

import time

import pytest
import zenoh
from proc_helpers import vogs_cp_argv, wait_until

from vogs_cp import protocol
from vogs_cp.broker.zenoh_config import loopback_endpoint, make_config
from vogs_cp.broker.zenoh_log import refusal_reason
from vogs_cp.protocol import keys

pytestmark = pytest.mark.integration

RUN = "r5logins"


def test_the_routers_words_for_a_refused_login_are_read_as_reasons():
    line = ("2026-12-23T23:47:14.413584Z DEBUG acc-0 ThreadId(05) zenoh_transport::unicast::establishment::accept: "
            "UsrPwd extension - Recv OpenSyn. Invalid password. at /root/usrpwd.rs:424.")
    assert refusal_reason(line) == "password"
    assert refusal_reason(line.replace("Invalid password", "Invalid user")) == "user"
    assert refusal_reason(line.replace("Recv OpenSyn. Invalid password", "Recv InitSyn. Expected extension")) == \
        "no_login"
    assert refusal_reason("\x1b[2m" + line.replace("Invalid password", "Decoding error") + "\x1b[0m") == "other"
    assert refusal_reason("... accept: New transport link accepted from a to b") is None


def test_refused_logins_are_logged_and_counted_by_the_broker(processes, free_tcp_port, tmp_path):
    agent = "641"
    user, password = keys.login_user(run=RUN, identity=agent), "pw-641"
    users = tmp_path / "zenoh-users.txt"
    users.write_text(f"{user}:{password}\n{keys.login_user(run=RUN, identity=protocol.BROKER_ID)}:pw-broker\n")
    endpoint = loopback_endpoint(free_tcp_port)
    proc = processes.start(vogs_cp_argv("broker", "--run", RUN, "--listen", endpoint, "--zenoh-users", str(users)),
                           name="broker")
    wait_until(lambda: proc.poll() is not None or f"broker for run {RUN} up" in processes.output(proc),
               timeout_s=60.0, what="the broker to come up")
    for auth in ((user, "wrong"), ("someone@vogs-elsewhere", "x"), None):
        config = make_config(mode="client", connect=[endpoint], auth=auth)
        with pytest.raises(zenoh.ZError):
            zenoh.open(config)
    wait_until(lambda: processes.output(proc).count("the router refused a Zenoh login") == 3, timeout_s=10.0,
               what="three refusals in the broker's log")
    log = processes.output(proc)
    for why in ("a wrong password for a user of the run (1 refused", "a user not of the run (2 refused",
                "the client presented no login (3 refused"):
        assert why in log, log[-2000:]
    assert "\x1b[" not in log  # no terminal colours in the log file

    # one frame of a one-agent run: the broker's Stats of it carry the count
    session = zenoh.open(make_config(mode="client", connect=[endpoint], auth=(user, password)))
    try:
        stats = []
        session.declare_subscriber(keys.key("stats", run=RUN, agent=protocol.BROKER_ID),
                                   lambda s: stats.append(protocol.decode(s.payload.to_bytes())))
        token = session.liveliness().declare_token(keys.key("alive", run=RUN, agent=agent))
        wait_until(lambda: f"agent {agent} joined" in processes.output(proc), timeout_s=10.0, what="the join")
        time.sleep(0.2)
        session.put(keys.key("stats", run=RUN, agent=agent), protocol.encode(protocol.Stats(agent, 0, "sender", {})))
        wait_until(lambda: stats, timeout_s=10.0, what="the broker's Stats of frame 0")
        token.undeclare()
    finally:
        session.close()
    counters = stats[0].counters
    assert {k: v for k, v in counters.items() if k.startswith("dropped/login/")} == {
        "dropped/login/password": 1.0, "dropped/login/user": 1.0, "dropped/login/no_login": 1.0}
