"""`vogs-cp broker`: the Zenoh router and V2X channel process of one run, started by `vogs-cp run`'s launcher.

The flags it shares with `vogs-cp run` (--channel and its overrides --rate, --latency, --jitter, --loss, --range,
--queue-age; --clock, --speed, --seed) are rows of the run's one settings table, declared in broker/settings.py
and read there by the same readers and checks as the run's (`--rate 6M` reads as in `vogs-cp run`, `--latency -5`
is refused with its message); --zenoh-config and the switch --shared-medium come too. The launcher writes them
with ``broker_argv`` (tests/agents/test_config.py checks that each parses here to the run's value). The others are
the broker's own: --run, --out, --listen, --registry, --secrets-fd (--secrets-file through --host-prefix),
--zenoh-users and --launcher-timeout (the run's --start-timeout: a launcher that died before its liveliness token
came leaves no broker listening), which the launcher sets for each run, and --pdr-midpoint, --pdr-slope (rows of
broker/settings.py too), --connect, --zenoh-shm and --log-level, which no run setting reaches.
"""

from __future__ import annotations

import argparse
import logging
import signal
import threading
import time
from pathlib import Path

from vogs_cp.broker.settings import add_setting_arguments, channel_config_from_args
from vogs_cp.broker.zenoh_config import add_zenoh_arguments
from vogs_cp.lifeline import STOP_SIGNALS
from vogs_cp.settings import Setting, bounded

log = logging.getLogger(__name__)

# the launcher passes its --start-timeout: a launcher that died before its liveliness token came (so neither the
# token's going nor its end of the run can ever reach a broker on another host) leaves no router listening
LAUNCHER_TIMEOUT = Setting(
    "--launcher-timeout", "launcher_timeout_s", float,
    "stop when the launcher's liveliness token has not come this many seconds after the start (default: wait)",
    check=bounded(low=0, strict=True, what=" (s)"))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--run", required=True, metavar="RUN_ID", help="the run id isolating this run's keys")
    parser.add_argument("--out", type=Path, help="folder for links.jsonl (default: none written)")
    parser.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    parser.add_argument("--registry", type=Path, help="the run's public key registry: verify every message by role")
    secrets = parser.add_mutually_exclusive_group()
    secrets.add_argument("--secrets-fd", type=int, help="inherited file descriptor with the broker's credentials")
    secrets.add_argument("--secrets-file", type=Path, help="file with the broker's credentials")
    parser.add_argument("--zenoh-users", type=Path,
                        help="file of USER:PASSWORD lines the router admits, USER being IDENTITY@vogs-RUN: each "
                             "login may then publish and subscribe only on its identity's keys (Zenoh access control)")
    parser.add_argument(LAUNCHER_TIMEOUT.flag, dest=LAUNCHER_TIMEOUT.field, type=LAUNCHER_TIMEOUT.argparse_type(),
                        metavar="S", help=LAUNCHER_TIMEOUT.help)
    add_setting_arguments(parser)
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
    # the launcher's end of the run, or its token gone: stop, as a broker on another host gets no signal from it
    broker.launcher.on_left(stop.set)
    if config.zenoh_users is not None:  # the router's refused logins, counted and in this log (zenoh_log)
        from vogs_cp.broker.zenoh_log import watch_refused_logins

        watch_refused_logins(broker.refused_login)
    try:
        broker.start()
        started = time.monotonic()
        while not stop.wait(0.5):
            if broker.error is not None:
                raise BrokerError(f"the broker's worker failed: {broker.error!r}")
            waited = time.monotonic() - started
            if args.launcher_timeout_s is not None and not broker.launcher.seen and waited > args.launcher_timeout_s:
                log.warning("broker: no launcher came within %.0f s of the start (--launcher-timeout): shutting "
                            "down", args.launcher_timeout_s)
                break
        if broker.launcher.left is not None:
            log.info("broker: %s: shutting down", broker.launcher.left)
    finally:
        broker.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0
