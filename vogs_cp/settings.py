"""The grammar of settings: how a flag's text reads and what values it admits, for every process of a run.

A ``Setting`` row names its flag, the field it sets, its reader (text -> value) and its check (flag, value ->
ConfigError or nothing). The run's table (agents/config.py's ``SETTINGS``) is made of such rows, and the
broker's shared flags (broker/settings.py) are rows of that same table, so a value reads and is refused the same
way in `vogs-cp run`, a run file, a sweep axis and the broker. Standard library only: the broker imports it and
may not import agents, torch or numba.
"""

from __future__ import annotations

import argparse
import re
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from vogs_cp.errors import VogsCpError


class ConfigError(VogsCpError):
    """A bad flag or run-file value; the message names the setting."""


Check = Callable[[str, Any], None]  # (flag, value) -> None, or ConfigError naming the flag


@dataclass(frozen=True)
class Setting:
    """One flag of the table: the field it sets, how its text reads, what it admits and where it travels."""

    flag: str
    field: str
    parse: Callable[[str], Any]  # text -> value; raises ConfigError (or ValueError / TypeError)
    help: str
    to_broker: bool = False  # the broker takes the same flag with the same value
    check: Check | None = None  # None: every value the reader returns is valid

    def value_of(self, text: Any, *, flag: str | None = None) -> Any:
        """The value of ``text`` (a flag's text or a run file's value; a list reads as its comma-joined items),
        not yet checked; errors name ``flag`` (default this setting's own)."""
        flag = flag or self.flag
        try:
            return self.parse(",".join(map(str, text)) if isinstance(text, list) else text)
        except ConfigError as exc:
            message = str(exc)
            raise ConfigError(flag + message[len(self.flag):] if message.startswith(self.flag) else message) from None
        except (TypeError, ValueError):
            raise ConfigError(f"{flag}: {text!r} is not a valid value") from None

    def read(self, text: Any, *, flag: str | None = None) -> Any:
        """``value_of`` and then the check: what `vogs-cp run` takes, or ConfigError naming ``flag``."""
        value = self.value_of(text, flag=flag)
        if self.check is not None:
            self.check(flag or self.flag, value)
        return value

    def argparse_type(self) -> Callable[[str], Any]:
        """An argparse ``type=`` that reads and checks as ``read`` does (argparse prints the message)."""
        def read(text: str) -> Any:
            try:
                return self.read(text)
            except ConfigError as exc:
                raise argparse.ArgumentTypeError(str(exc)) from None
        read.setting = self  # type: ignore[attr-defined] - tests find the row a parser's flag was made from
        return read


def named(parse: Callable[..., Any], flag: str) -> Callable[[str], Any]:
    """A reader that names ``flag`` in its errors."""
    return lambda text: parse(text, name=flag)


def choice(*options: str) -> Check:
    def check(flag: str, value: Any) -> None:
        if value not in options:
            raise ConfigError(f"{flag}: {value!r} is not one of {', '.join(options)}")
    return check


def bounded(*, low: float, strict: bool, what: str = "", high: float | None = None) -> Check:
    """Finite and at least ``low`` (above it when ``strict``), at most ``high``; None passes (the default)."""
    def check(flag: str, value: Any) -> None:
        if value is None:
            return
        if value != value or value in (float("inf"), float("-inf")):
            raise ConfigError(f"{flag} must be a finite number, got {value}")
        if value < low or (strict and value == low) or (high is not None and value > high):
            bound = f"be in [{low:g}, {high:g}]" if high is not None else ("be positive" if strict and low == 0 else
                                                                         "be at least 1" if low == 1 else
                                                                         "not be negative")
            raise ConfigError(f"{flag} must {bound}{what}, got {value}")
    return check


_SIZE = re.compile(r"^\s*(\d+(?:\.\d+)?)\s*([kKmMgG]?i?[bB]?)?\s*$")
_UNITS = {"": 1, "b": 1, "kb": 1000, "mb": 1000**2, "gb": 1000**3, "kib": 1024, "mib": 1024**2, "gib": 1024**3}


def parse_bytes(text: str | int | float, *, name: str = "--budget") -> int:
    """'300KB' -> 300000, '20KiB' -> 20480, '1MB' -> 1000000, '512' -> 512 (SI for KB/MB, IEC for KiB/MiB)."""
    if isinstance(text, int | float) and not isinstance(text, bool):
        if text < 0:
            raise ConfigError(f"{name} must not be negative, got {text}")
        return int(text)
    match = _SIZE.match(str(text))
    unit = (match.group(2) or "").lower() if match else None
    if unit is not None and unit and not unit.endswith("b"):
        unit += "b"
    if match is None or unit not in _UNITS:
        raise ConfigError(f"{name}: {text!r} is not a size; use e.g. 20000, 300KB, 20KiB or 1MB")
    return int(round(float(match.group(1)) * _UNITS[unit]))


_RATE = re.compile(r"^\s*(\d+(?:\.\d+)?(?:[eE][+-]?\d+)?)\s*([kKmMgG]?)(?:bps|bit/s)?\s*$")
_RATE_UNITS = {"": 1.0, "k": 1e3, "m": 1e6, "g": 1e9}


def parse_rate(text: str | int | float, *, name: str = "--rate") -> float:
    """'6000000', '6e6', '6M' or '27Mbps' -> bit/s."""
    if isinstance(text, int | float) and not isinstance(text, bool):
        return float(text)
    match = _RATE.match(str(text))
    if match is None:
        raise ConfigError(f"{name}: {text!r} is not a rate; use bit/s such as 6000000, 6e6, 6M or 27Mbps")
    return float(match.group(1)) * _RATE_UNITS[match.group(2).lower()]


__all__ = ["Check", "ConfigError", "Setting", "bounded", "choice", "named", "parse_bytes", "parse_rate"]
