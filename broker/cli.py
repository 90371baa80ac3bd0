"""`vogs-cp broker`: the Zenoh router and V2X channel process of one run, started by `vogs-cp run`'s launcher.

The flags it shares with `vogs-cp run` are agents/config.py's settings marked ``to_broker`` (--channel and
its overrides --rate, --latency, --jitter, --loss, --range, --queue-age; --clock, --speed, --seed,
--zenoh-config) and the switch --shared-medium: the launcher writes them with ``broker_argv``, values already
read and checked there (tests/agents/test_config.py checks that each parses here to the run's value). The
others are the broker's own: --run, --out, --listen, --registry, --secrets-fd (--secrets-file through
--host-prefix) and --zenoh-users, which the launcher sets for each run, and --pdr-midpoint, --pdr-slope,
--connect, --zenoh-shm and --log-level, which no run setting reaches.
"""

from __future__ import annotations

import argparse
import logging
import math
import signal
import threading
from pathlib import Path

from vogs_cp.broker.channel import PRESETS, ChannelConfig, preset
from vogs_cp.broker.zenoh_config import add_zenoh_arguments
from vogs_cp.lifeline import STOP_SIGNALS
from vogs_cp.protocol.names import CLOCKS, VIRTUAL

log = logging.getLogger(__name__)

# flag -> (LinkParams field, help)
_CHANNEL_FLAGS: dict[str, tuple[str, str]] = {
    "--rate": ("rate_bps", "link rate in bit/s ('inf': unlimited); overrides the preset"),
    "--latency": ("latency_ms", "base latency in ms"),
    "--jitter": ("jitter_ms", "latency jitter in ms, drawn uniformly from [0, JITTER)"),
    "--loss": ("loss", "packet loss probability at any distance"),
    "--pdr-midpoint": ("pdr_midpoint_m", "distance in m where the logistic delivery ratio halves"),
    "--pdr-slope": ("pdr_slope_per_m", "steepness of the logistic delivery ratio, 1/m"),
    "--range": ("range_m", "range cutoff in m: nothing farther is delivered"),
    "--queue-age": ("queue_age_ms", "maximum time in ms a packet may wait for the link"),
}


def add_channel_arguments(parser: argparse.ArgumentParser) -> None:
    """The channel flags: ``--channel PRESET`` and overrides of each link parameter."""
    group = parser.add_argument_group("channel")
    group.add_argument(
        "--channel", default="ideal", choices=sorted(PRESETS), help="channel preset (default ideal)"
    )
    for flag, (dest, text) in _CHANNEL_FLAGS.items():
        group.add_argument(flag, dest=f"channel_{dest}", type=float, metavar="X", help=text)
    group.add_argument(
        "--shared-medium",
        action="store_true",
        default=None,
        help="senders within range of each other share one channel rate",
    )


def channel_config_from_args(args: argparse.Namespace) -> ChannelConfig:
    """The preset named by ``--channel`` with the overrides given on the command line."""
    overrides: dict[str, float | None] = {}
    for dest, _ in _CHANNEL_FLAGS.values():
        value = getattr(args, f"channel_{dest}", None)
        if value is None:
            continue
        if dest == "rate_bps" and math.isinf(value):
            value = None  # unlimited
        overrides[dest] = value
    return preset(args.channel, shared_medium=getattr(args, "shared_medium", None), **overrides)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--run", required=True, metavar="RUN_ID", help="the run id isolating this run's keys")
    parser.add_argument("--clock", default=VIRTUAL, choices=CLOCKS, help=f"default {VIRTUAL}")
    parser.add_argument("--seed", type=int, default=0, help="seed of the channel's random draws")
    parser.add_argument("--out", type=Path, help="folder for links.jsonl (default: none written)")
    parser.add_argument("--speed", type=float, default=1.0, help="real-time clock speed factor (default 1)")
    parser.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    parser.add_argument("--registry", type=Path, help="the run's public key registry: verify every message by role")
    secrets = parser.add_mutually_exclusive_group()
    secrets.add_argument("--secrets-fd", type=int, help="inherited file descriptor with the broker's credentials")
    secrets.add_argument("--secrets-file", type=Path, help="file with the broker's credentials")
    parser.add_argument("--zenoh-users", type=Path,
                        help="file of USER:PASSWORD lines the router admits, USER being IDENTITY@vogs-RUN: each "
                             "login may then publish and subscribe only on its identity's keys (Zenoh access control)")
    add_channel_arguments(parser)
    add_zenoh_arguments(parser)


def main(args: argparse.Namespace) -> int:
    from vogs_cp import protocol
    from vogs_cp.broker.process import Broker, BrokerConfig, BrokerError, limit_malloc_arenas

    limit_malloc_arenas()  # before Zenoh's threads allocate: a flood's large messages leave no arena behind

    credentials = None
    if args.secrets_fd is not None or args.secrets_file is not None:
        credentials = protocol.read_credentials(fd=args.secrets_fd, path=args.secrets_file)
    config = BrokerConfig(
        run_id=args.run,
        clock=args.clock,
        channel=channel_config_from_args(args),
        seed=args.seed,
        out=args.out,
        speed=args.speed,
        listen=tuple(args.listen or ()),
        connect=tuple(args.connect or ()),
        zenoh_config=args.zenoh_config,
        shm=args.zenoh_shm,
        registry=args.registry,
        credentials=credentials,
        zenoh_users=args.zenoh_users,
    )
    stop = threading.Event()

    def on_signal(signum: int, _frame: object) -> None:
        log.info("broker got %s: shutting down", signal.Signals(signum).name)
        stop.set()

    previous = {sig: signal.signal(sig, on_signal) for sig in STOP_SIGNALS}  # SIGHUP (a closed terminal) too
    broker = Broker(config)
    if config.zenoh_users is not None:  # the router's refused logins, counted and in this log (zenoh_log)
        from vogs_cp.broker.zenoh_log import watch_refused_logins

        watch_refused_logins(broker.refused_login)
    try:
        broker.start()
        while not stop.wait(0.5):
            if broker.error is not None:
                raise BrokerError(f"the broker's worker failed: {broker.error!r}")
    finally:
        broker.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0
