"""The launcher's word on agents that are not ready in time: each one and the start-up step its log shows."""

from __future__ import annotations

from types import SimpleNamespace

from vogs_cp.agents.launch import launcher
from vogs_cp.agents.launch.launcher import Child, _agent_step, _not_ready, _start


def child(tmp_path, name: str, text: str) -> Child:
    log = tmp_path / f"{name}.log"
    log.write_text(text)
    return Child(name, proc=None, log_path=log, critical=False)


def test_not_ready_names_each_agent_and_its_last_step(tmp_path):
    slow = child(tmp_path, "941", "x INFO agent 941 step: loading the models\n"
                                  "x INFO agent 941 step: warming up the encoder (compiled kernels, one blank frame)\n")
    silent = child(tmp_path, "1261", "x INFO agent 1261: waiting for the router to listen on tcp/127.0.0.1:1\n")
    ready = child(tmp_path, "493", "x INFO agent 493 step: ready\n")
    assert _agent_step(slow) == "warming up the encoder (compiled kernels, one blank frame)"
    assert "no step logged yet" in _agent_step(silent) and "waiting for the router" in _agent_step(silent)
    launch = SimpleNamespace(resolved=SimpleNamespace(cavs=("493", "941", "1261")),
                             children={"493": ready, "941": slow, "1261": silent})
    text = _not_ready(launch, alive={"493"})
    assert "agent 941 at: warming up the encoder" in text and "agent 1261 at: no step logged yet" in text
    assert "493" not in text.replace(str(tmp_path), "")


def test_not_ready_names_a_broker_that_listens_but_has_not_subscribed(tmp_path):
    broker = child(tmp_path, "broker", "x INFO broker: router listening\n")
    launch = SimpleNamespace(resolved=SimpleNamespace(cavs=("493",)),
                             children={"broker": broker, "493": child(tmp_path, "493", "x INFO agent 493 step: ready\n")})
    text = _not_ready(launch, alive={"493"})
    assert text == f"the broker listens but has not said it is subscribed (its log: {broker.log_path})"
    assert _not_ready(launch, alive={"493", "broker"}) == ""


def test_an_agent_the_fork_server_cannot_start_starts_on_its_own(tmp_path, monkeypatch, caplog):
    def no_server(argv, **kwargs):
        raise OSError("no folder for the server's socket")

    started = []
    monkeypatch.setattr(launcher, "spawn_forked", no_server)
    monkeypatch.setattr(launcher, "spawn", lambda argv, **kwargs: started.append((argv, kwargs)) or "the process")
    (tmp_path / "logs").mkdir()
    launch = SimpleNamespace(out=tmp_path, config=SimpleNamespace(host_prefixes=dict), secrets=None, children={})
    child = _start(launch, "941", ["agent", "--cav", "941"], critical=False)
    assert child.proc == "the process" and started[0][0] == ["agent", "--cav", "941"]
    assert started[0][1]["log_path"] == tmp_path / "logs" / "941.log"
    assert "agent 941: the fork server could not start it (no folder for the server's socket)" in caplog.text


def test_vogs_cp_fork_0_starts_every_agent_on_its_own(tmp_path, monkeypatch):
    def forked(argv, **kwargs):
        raise AssertionError("VOGS_CP_FORK=0: no agent is forked")

    started = []
    monkeypatch.setenv("VOGS_CP_FORK", "0")
    monkeypatch.setattr(launcher, "spawn_forked", forked)
    monkeypatch.setattr(launcher, "spawn", lambda argv, **kwargs: started.append(argv) or "the process")
    (tmp_path / "logs").mkdir()
    launch = SimpleNamespace(out=tmp_path, config=SimpleNamespace(host_prefixes=dict), secrets=None, children={})
    assert _start(launch, "941", ["agent", "--cav", "941"], critical=False).proc == "the process"
    assert started == [["agent", "--cav", "941"]]
