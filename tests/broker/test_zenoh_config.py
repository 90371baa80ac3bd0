"""The shared Zenoh config: loopback only, no scouting, no shm, user files and flags layered."""

from __future__ import annotations

import argparse
import json
import socket
import threading
import time

import pytest

from vogs_cp.broker.zenoh_config import (
    ZenohConfigError,
    add_zenoh_arguments,
    config_from_args,
    free_port,
    loopback_endpoint,
    make_config,
    tcp_address,
    wait_until_listening,
)


def _get(config, key):
    return json.loads(config.get_json(key))


@pytest.mark.parametrize("mode", ["router", "peer", "client"])
def test_defaults_stay_on_loopback_without_scouting_or_shm(mode):
    config = make_config(mode=mode)
    assert _get(config, "mode") == mode
    assert _get(config, "scouting/multicast/enabled") is False
    assert _get(config, "scouting/gossip/enabled") is False
    assert _get(config, "transport/shared_memory/enabled") is False
    listen = _get(config, "listen/endpoints")
    assert all("127.0.0.1" in endpoint for endpoint in listen)
    assert all("[::]" not in endpoint and "0.0.0.0" not in endpoint for endpoint in listen)


def test_router_listens_and_client_connects_to_default_port_client_never_listens():
    assert _get(make_config(mode="router"), "listen/endpoints") == ["tcp/127.0.0.1:7447"]
    client = make_config(mode="client")
    assert _get(client, "listen/endpoints") == []
    assert _get(client, "connect/endpoints") == ["tcp/127.0.0.1:7447"]


def test_flags_override_the_users_file(tmp_path):
    path = tmp_path / "z.json5"
    path.write_text(
        "{ // a user's file\n"
        '  listen: { endpoints: ["tcp/127.0.0.1:9001"] },\n'
        '  connect: { endpoints: ["tcp/127.0.0.1:9002"] },\n'
        "  scouting: { gossip: { enabled: true } },\n"
        "}\n"
    )
    from_file = make_config(mode="router", config_file=path)
    assert _get(from_file, "listen/endpoints") == ["tcp/127.0.0.1:9001"]
    assert _get(from_file, "connect/endpoints") == ["tcp/127.0.0.1:9002"]
    assert _get(from_file, "scouting/gossip/enabled") is True  # the user's explicit choice
    assert _get(from_file, "scouting/multicast/enabled") is False

    flagged = make_config(mode="router", config_file=path, listen=["tcp/127.0.0.1:9003"])
    assert _get(flagged, "listen/endpoints") == ["tcp/127.0.0.1:9003"]
    assert _get(flagged, "connect/endpoints") == ["tcp/127.0.0.1:9002"]


def test_argparse_flags_reach_the_config(tmp_path):
    parser = argparse.ArgumentParser()
    add_zenoh_arguments(parser)
    args = parser.parse_args(
        ["--connect", "tcp/127.0.0.1:9100", "--connect", "tcp/127.0.0.1:9101", "--zenoh-shm"]
    )
    config = config_from_args(args, mode="client")
    assert _get(config, "connect/endpoints") == ["tcp/127.0.0.1:9100", "tcp/127.0.0.1:9101"]
    assert _get(config, "transport/shared_memory/enabled") is True


def test_bad_inputs_raise_typed_errors_naming_the_thing(tmp_path):
    with pytest.raises(ZenohConfigError, match="zenoh mode 'server' is not one of"):
        make_config(mode="server")
    with pytest.raises(ZenohConfigError, match="--listen endpoint '127.0.0.1:7447' is not PROTOCOL/ADDRESS"):
        make_config(mode="router", listen=["127.0.0.1:7447"])
    missing = tmp_path / "nope.json5"
    with pytest.raises(ZenohConfigError, match="nope.json5' does not exist"):
        make_config(mode="client", config_file=missing)
    broken = tmp_path / "broken.json5"
    broken.write_text("{ listen: [[[ }")
    with pytest.raises(ZenohConfigError, match="broken.json5' is not valid"):
        make_config(mode="client", config_file=broken)
    with pytest.raises(ZenohConfigError, match="port 0 is outside"):
        loopback_endpoint(0)


def test_tcp_address_reads_tcp_endpoints_only():
    assert tcp_address("tcp/127.0.0.1:7447") == ("127.0.0.1", 7447)
    assert tcp_address("tcp/[::1]:7447") == ("::1", 7447)
    assert tcp_address("tcp/host.example:80#iface=lo") == ("host.example", 80)
    assert tcp_address("udp/127.0.0.1:7447") is None
    assert tcp_address("tcp/127.0.0.1") is None


def test_wait_until_listening_waits_for_a_late_listener_and_gives_up():
    port = free_port()
    endpoint = loopback_endpoint(port)
    assert wait_until_listening([endpoint], timeout_s=0.3) is False  # nothing there
    with pytest.raises(ZenohConfigError, match="router died"):
        wait_until_listening([endpoint], timeout_s=5.0, gave_up=lambda: "router died")
    server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)

    def listen_later():
        time.sleep(0.3)
        server.bind(("127.0.0.1", port))
        server.listen()

    thread = threading.Thread(target=listen_later)
    thread.start()
    try:
        assert wait_until_listening([endpoint], timeout_s=10.0) is True
    finally:
        thread.join()
        server.close()
    assert wait_until_listening(["quic/127.0.0.1:1"], timeout_s=0.0) is True  # not probed


def test_zenohs_largest_message_is_what_a_frame_can_need_unless_the_file_says(tmp_path):
    from vogs_cp.broker.zenoh_config import MAX_ZENOH_MESSAGE_BYTES
    from vogs_cp.protocol import MAX_MESSAGE_BYTES

    assert MAX_MESSAGE_BYTES < MAX_ZENOH_MESSAGE_BYTES < 2 * MAX_MESSAGE_BYTES
    for mode in ("router", "peer", "client"):
        assert _get(make_config(mode=mode), "transport/link/rx/max_message_size") == MAX_ZENOH_MESSAGE_BYTES
    path = tmp_path / "big.json5"
    path.write_text("{ transport: { link: { rx: { max_message_size: 268435456 } } } }\n")
    assert _get(make_config(mode="router", config_file=path), "transport/link/rx/max_message_size") == 1 << 28


def test_a_router_takes_the_largest_packet_and_drops_a_longer_message(zenoh_shm_guard):
    """Over a real link (no shared memory, as a run): a MAX_MESSAGE_BYTES payload with an rx attachment on a run's
    key reaches the router's subscriber; one longer than MAX_ZENOH_MESSAGE_BYTES is dropped at reassembly, and
    the link goes on."""
    import zenoh

    from vogs_cp.broker.zenoh_config import MAX_ZENOH_MESSAGE_BYTES
    from vogs_cp.protocol import MAX_MESSAGE_BYTES, keys

    endpoint = loopback_endpoint(free_port())
    got: list[int] = []
    arrived = threading.Event()
    with zenoh.open(make_config(mode="router", listen=[endpoint])) as router:
        key = keys.key("rx", run="r0123456789", dst="-1", src="1234567890123456")

        def on_sample(sample):
            got.append(len(sample.payload))
            arrived.set()

        sub = router.declare_subscriber(key, on_sample)
        with zenoh.open(make_config(mode="client", connect=[endpoint])) as client:
            pub = client.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
            attachment = json.dumps({"t_delivery_ns": 2**62, "latency_ms": 123.456}).encode()
            for n in (MAX_MESSAGE_BYTES, MAX_ZENOH_MESSAGE_BYTES + 1, 10):
                arrived.clear()
                pub.put(bytes(n), attachment=attachment)
                arrived.wait(5.0 if n <= MAX_MESSAGE_BYTES else 1.0)
            deadline = time.monotonic() + 5.0
            while 10 not in got and time.monotonic() < deadline:
                time.sleep(0.05)
            pub.undeclare()
        sub.undeclare()
    assert got == [MAX_MESSAGE_BYTES, 10]
