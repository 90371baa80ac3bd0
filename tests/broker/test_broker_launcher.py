"""The broker watches the launcher (issue 33): a broker started on another host (`--host-prefix broker='ssh
host-b'`) gets no signal when its run ends, so its worker notes the launcher's token going and its signed end of
the run, and `vogs-cp broker` stops on either. In-process, without Zenoh; `lifeline.LauncherWatch` alone too."""

from __future__ import annotations

from recording_broker import RecordingBroker

from vogs_cp import protocol
from vogs_cp.broker.process import BrokerConfig
from vogs_cp.lifeline import END_ROLE, LAUNCHER_ENDED, LAUNCHER_GONE, LauncherWatch
from vogs_cp.protocol import keys

RUN, SENDER = "r1", "641"


def _token(broker: RecordingBroker, agent: str, joined: bool) -> None:
    broker.feed("alive", keys.key("alive", run=RUN, agent=agent), joined=joined)


def _stats(broker: RecordingBroker, message: protocol.Stats, signer: protocol.Signer | None = None) -> None:
    broker.feed("stats", keys.key("stats", run=RUN, agent=message.agent), protocol.encode(message, signer=signer))


def test_the_launchers_token_going_is_the_launcher_leaving():
    broker = RecordingBroker(BrokerConfig(RUN))
    told = []
    broker.launcher.on_left(lambda: told.append(broker.launcher.left))
    _token(broker, SENDER, True)
    _token(broker, protocol.LAUNCHER_ID, True)
    _token(broker, SENDER, False)  # an agent leaving ends nothing
    assert broker.launcher.seen and broker.launcher.left is None and not told
    _token(broker, protocol.LAUNCHER_ID, False)
    assert broker.launcher.left == LAUNCHER_GONE and told == [LAUNCHER_GONE]
    assert protocol.LAUNCHER_ID not in broker.scheduler.alive  # the launcher sends no frames: never waited for


def test_the_launchers_end_of_the_run_counts_only_signed_by_the_launcher(tmp_path):
    launcher, forger = (protocol.Signer(protocol.LAUNCHER_ID, protocol.generate_keypair()[0]) for _ in range(2))
    registry = protocol.KeyRegistry({protocol.LAUNCHER_ID: launcher.public_key})
    registry.save(tmp_path / "registry.json")
    broker = RecordingBroker(BrokerConfig(RUN, registry=tmp_path / "registry.json"))
    end = protocol.Stats(protocol.LAUNCHER_ID, 0, END_ROLE, {"complete": 1.0})
    _stats(broker, end)  # unsigned
    _stats(broker, end, signer=forger)  # in the launcher's name, with another key
    _stats(broker, protocol.Stats(protocol.LAUNCHER_ID, 0, "start", {}), signer=launcher)  # not the end
    assert broker.launcher.left is None
    assert broker.dropped == {"stats/unsigned": 1, "stats/signature": 1}
    _stats(broker, end, signer=launcher)
    assert broker.launcher.left == LAUNCHER_ENDED


def test_a_launcher_watch_checks_its_stats_where_it_is_read_and_stays_left():
    checked = []

    def is_end(payload: bytes) -> bool:
        checked.append(payload)
        return payload == b"end"

    watch = LauncherWatch(is_end=is_end)
    watch.stats(b"start")
    watch.stats(b"end")  # as a Zenoh callback would: kept, not checked
    assert checked == []
    assert watch.left == LAUNCHER_ENDED and checked == [b"start", b"end"] and watch.left_at is not None
    watch.token(False)  # the token going afterwards changes nothing
    assert watch.left == LAUNCHER_ENDED
    late = []
    watch.on_left(lambda: late.append(True))  # registered once it has left: called at once
    assert late == [True]
