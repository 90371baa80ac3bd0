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
