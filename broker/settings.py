"""The settings the broker takes: rows of the run's one table (vogs_cp.settings), declared here because the broker
owns the channel and may not import agents.

``SHARED`` are the rows `vogs-cp run` also has (agents/config.py puts them in its ``SETTINGS``, marked
``to_broker``): the launcher hands their values over as these same flags, and the broker reads them with these
same readers and checks, so a value the run refuses the broker refuses with the same message. ``OWN`` are the
broker's alone (the logistic delivery ratio of a hand-made channel): no run setting reaches them. ``DEFAULTS``
are the run's defaults of the shared ones (RunConfig takes them from here).
"""

from __future__ import annotations

import argparse
from typing import Any

from vogs_cp.broker.channel import PRESETS, ChannelConfig, preset
from vogs_cp.protocol.names import CLOCKS, REALTIME, VIRTUAL
from vogs_cp.settings import Setting, bounded, choice, named, parse_rate

DEFAULTS: dict[str, Any] = {"channel": "ideal", "clock": VIRTUAL, "speed": 1.0, "seed": 0}

# the channel's link parameters (broker.channel.LinkParams fields) a flag may override on top of the preset
LINK_FIELDS = ("rate_bps", "latency_ms", "jitter_ms", "loss", "range_m", "queue_age_ms", "pdr_midpoint_m",
               "pdr_slope_per_m")

SHARED: tuple[Setting, ...] = (
    Setting("--channel", "channel", str, f"channel preset: {', '.join(PRESETS)}", to_broker=True,
            check=choice(*PRESETS)),
    Setting("--rate", "rate_bps", named(parse_rate, "--rate"), "link rate in bit/s, e.g. 6M or 27Mbps (overrides "
            "the preset)", to_broker=True, check=bounded(low=0, strict=True, what=" (bit/s)")),
    Setting("--latency", "latency_ms", float, "base latency in ms", to_broker=True,
            check=bounded(low=0, strict=False, what=" (ms)")),
    Setting("--jitter", "jitter_ms", float, "latency jitter in ms, drawn uniformly from [0, JITTER)", to_broker=True,
            check=bounded(low=0, strict=False, what=" (ms)")),
    Setting("--loss", "loss", float, "packet loss probability at any distance", to_broker=True,
            check=bounded(low=0, strict=False, high=1, what=" (a probability)")),
    Setting("--range", "range_m", float, "channel range cutoff in m: nothing farther is delivered", to_broker=True,
            check=bounded(low=0, strict=True, what=" (m)")),
    Setting("--queue-age", "queue_age_ms", float, "maximum time in ms a packet may wait for the link",
            to_broker=True, check=bounded(low=0, strict=True, what=" (ms)")),
    Setting("--clock", "clock", str, f"{VIRTUAL} (deterministic) or {REALTIME}", to_broker=True,
            check=choice(*CLOCKS)),
    Setting("--speed", "speed", float, "real-time clock speed factor", to_broker=True,
            check=bounded(low=0, strict=True)),
    Setting("--seed", "seed", int, "seed of every random choice", to_broker=True),
)
OWN: tuple[Setting, ...] = (
    Setting("--pdr-midpoint", "pdr_midpoint_m", float, "distance in m where the logistic delivery ratio halves",
            check=bounded(low=0, strict=True, what=" (m)")),
    Setting("--pdr-slope", "pdr_slope_per_m", float, "steepness of the logistic delivery ratio, 1/m",
            check=bounded(low=0, strict=True, what=" (1/m)")),
)
SHARED_SWITCHES = {"--shared-medium": "senders within range of each other share one channel rate"}


def add_setting_arguments(parser: argparse.ArgumentParser) -> None:
    """The broker's flags of the table (SHARED and OWN) and --shared-medium, each read by its row."""
    group = parser.add_argument_group("channel and clock (the run's settings)")
    for s in (*SHARED, *OWN):
        default = DEFAULTS.get(s.field)
        text = s.help if default is None else f"{s.help} (default {default})"
        group.add_argument(s.flag, dest=s.field, type=s.argparse_type(), default=default,
                           metavar=s.flag[2:].upper(), help=text)
    for flag, text in SHARED_SWITCHES.items():
        group.add_argument(flag, dest=flag[2:].replace("-", "_"), action="store_true", default=None, help=text)


def channel_config_from_args(args: argparse.Namespace) -> ChannelConfig:
    """The preset named by ``--channel`` with the link overrides given on the command line."""
    overrides = {name: getattr(args, name) for name in LINK_FIELDS if getattr(args, name, None) is not None}
    return preset(args.channel, shared_medium=getattr(args, "shared_medium", None), **overrides)


__all__ = ["DEFAULTS", "OWN", "SHARED", "add_setting_arguments", "channel_config_from_args"]
