"""Settings of a run: one frozen dataclass, filled from a TOML run file and then from flags."""

from __future__ import annotations

import argparse
import re
import tomllib
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any

from vogs_cp.errors import VogsCpError


class ConfigError(VogsCpError):
    """A bad flag or run-file value; the message names the setting."""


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


ENCODERS = ("auto", "oracle", "learned")
FUSIONS = ("auto", "single", "zero-shot", "learned")
CLOCKS = ("virtual", "realtime")


@dataclass(frozen=True)
class RunConfig:
    """Everything that defines a run; `summary.json` records it."""

    data: str | None = None  # dataset root; None = the embedded default scenario
    scenario: str | None = None  # scenario name; None = the first of the split
    split: str | None = None  # None = the first split holding the scenario
    frames: int | None = None  # None = every frame of the scenario
    ego: str | None = None  # CAV id, comma list, "all"; None = the scenario's ego
    cavs: int | None = None  # use only the first K CAVs (sorted by id)
    encoder: str = "auto"  # learned when a trained checkpoint ships, else oracle
    fusion: str = "auto"  # learned when the checkpoint holds the fusion module, else zero-shot
    codec: str = "f32"
    budget: int | None = None  # bytes per frame an ego accepts from all senders together; None = unlimited
    selection: str = "confidence"
    max_gaussians: int = 25_600
    channel: str = "ideal"
    rate_bps: float | None = None
    latency_ms: float | None = None
    jitter_ms: float | None = None
    loss: float | None = None
    range_m: float | None = None  # channel range cutoff
    comm_range_m: float = 70.0  # OpenCOOD's communication range between CAVs
    queue_age_ms: float | None = None
    shared_medium: bool = False
    clock: str = "virtual"
    speed: float = 1.0
    deadline_ms: float = 100.0
    pose_noise: tuple[float, float] = (0.0, 0.0)  # sigma in m (x, y) and degrees (yaw)
    latency_compensation: bool = False
    sign: bool = True
    seed: int = 0
    out: str = "runs/latest"
    rerun: str = "save"  # "save" = <out>/scene.rrd; "none", "spawn", "serve[:PORT]", "save:PATH"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    zenoh_config: str | None = None

    def __post_init__(self) -> None:
        def choice(name: str, value: str, options: tuple[str, ...]) -> None:
            if value not in options:
                raise ConfigError(f"--{name.replace('_', '-')}: {value!r} is not one of {', '.join(options)}")

        choice("encoder", self.encoder, ENCODERS)
        choice("fusion", self.fusion, FUSIONS)
        choice("clock", self.clock, CLOCKS)
        for name in ("frames", "cavs"):
            value = getattr(self, name)
            if value is not None and value < 1:
                raise ConfigError(f"--{name} must be at least 1, got {value}")
        if self.max_gaussians < 1:
            raise ConfigError(f"--max-gaussians must be at least 1, got {self.max_gaussians}")
        if self.speed <= 0:
            raise ConfigError(f"--speed must be positive, got {self.speed}")
        if self.deadline_ms <= 0:
            raise ConfigError(f"--deadline must be positive (ms), got {self.deadline_ms}")
        if len(self.pose_noise) != 2 or min(self.pose_noise) < 0:
            raise ConfigError(f"--pose-noise takes two non-negative sigmas 'M,DEG', got {self.pose_noise}")
        if self.loss is not None and not 0.0 <= self.loss <= 1.0:
            raise ConfigError(f"--loss is a probability in [0, 1], got {self.loss}")

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


def _pose_noise(text: str) -> tuple[float, float]:
    try:
        parts = [float(v) for v in str(text).split(",")]
    except ValueError:
        raise ConfigError(f"--pose-noise: {text!r} is not 'M' or 'M,DEG' (e.g. 0.2,0.2)") from None
    if len(parts) == 1:
        parts = parts * 2
    if len(parts) != 2:
        raise ConfigError(f"--pose-noise: {text!r} is not 'M' or 'M,DEG' (e.g. 0.2,0.2)")
    return (parts[0], parts[1])


# flag -> (field, type, help); the TOML run file uses the field names.
_FLAGS: dict[str, tuple[str, Any, str]] = {
    "--data": ("data", str, "dataset root in the OPV2V layout (default: the embedded synthetic town)"),
    "--scenario": ("scenario", str, "scenario name (default: the first)"),
    "--split": ("split", str, "split holding the scenario (train, validate, test)"),
    "--frames": ("frames", int, "number of frames to run (default: all)"),
    "--ego": ("ego", str, "ego CAV id, a comma list, or 'all' (default: the scenario's ego)"),
    "--cavs": ("cavs", int, "use only the first K CAVs"),
    "--encoder": ("encoder", str, f"image-to-Gaussian encoder: {', '.join(ENCODERS)}"),
    "--fusion": ("fusion", str, f"fusion at the ego: {', '.join(FUSIONS)}"),
    "--codec": ("codec", str, "wire codec: f32, f16, compact"),
    "--budget": ("budget", parse_bytes, "bytes per frame an ego accepts from all senders (300KB, 20KiB, 1MB)"),
    "--selection": ("selection", str, "budgeted selection policy: confidence, random, stratified"),
    "--max-gaussians": ("max_gaussians", int, "Gaussians per agent and frame (default 25600)"),
    "--channel": ("channel", str, "channel preset: ideal, dsrc, dsrc-27, cv2x"),
    "--rate": ("rate_bps", float, "link rate in bit/s (overrides the preset)"),
    "--latency": ("latency_ms", float, "base latency in ms"),
    "--jitter": ("jitter_ms", float, "latency jitter in ms"),
    "--loss": ("loss", float, "packet loss probability"),
    "--range": ("range_m", float, "channel range cutoff in m"),
    "--comm-range": ("comm_range_m", float, "communication range between CAVs in m (default 70)"),
    "--queue-age": ("queue_age_ms", float, "maximum age of a queued packet in ms"),
    "--clock": ("clock", str, "virtual (deterministic) or realtime"),
    "--speed": ("speed", float, "real-time clock speed factor"),
    "--deadline": ("deadline_ms", float, "fusion deadline after capture in ms (default one frame, 100)"),
    "--pose-noise": ("pose_noise", _pose_noise, "pose noise sigmas 'M,DEG' on x, y and yaw"),
    "--seed": ("seed", int, "seed of every random choice"),
    "--out": ("out", str, "output folder (default runs/latest)"),
    "--rerun": ("rerun", str, "save (to <out>/scene.rrd), save:PATH.rrd, spawn, serve[:PORT], none"),
    "--zenoh-config": ("zenoh_config", str, "Zenoh JSON5 config file"),
}
_SWITCHES = {
    "--shared-medium": ("shared_medium", "senders within range share one channel rate"),
    "--latency-compensation": ("latency_compensation", "use late packets in the next frame, ego-motion compensated"),
    "--no-sign": ("sign", "switch Ed25519 signatures off"),
}


def add_run_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", help="TOML run file with the same settings (flags override it)")
    for flag, (name, _, text) in _FLAGS.items():
        parser.add_argument(flag, dest=name, default=None, help=text)
    for flag, (name, text) in _SWITCHES.items():
        parser.add_argument(flag, dest=name, action="store_const", const=flag != "--no-sign", default=None,
                            help=text)
    parser.add_argument("--listen", action="append", default=None, help="Zenoh endpoint the router listens on")
    parser.add_argument("--connect", action="append", default=None, help="Zenoh endpoint to connect to")


def _coerce(name: str, value: Any, flag: str) -> Any:
    known = {f.name: f for f in fields(RunConfig)}
    if name not in known:
        raise ConfigError(f"unknown setting {name!r} in the run file")
    for flag_name, (field_name, kind, _) in _FLAGS.items():
        if field_name == name:
            try:
                return kind(value) if not isinstance(value, list) else kind(",".join(map(str, value)))
            except ConfigError:
                raise
            except (TypeError, ValueError):
                raise ConfigError(f"{flag or flag_name}: {value!r} is not a valid value") from None
    if name in ("listen", "connect"):
        return tuple(value if isinstance(value, list) else [value])
    if isinstance(value, bool):
        return value
    raise ConfigError(f"{flag or name}: {value!r} is not a valid value")


def load_run_file(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"run file {path} does not exist") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"run file {path} is not valid TOML: {exc}") from None
    table = data.get("run", data)
    return {name.replace("-", "_"): _coerce(name.replace("-", "_"), v, f"{path}: {name}") for name, v in table.items()}


def config_from_args(args: argparse.Namespace) -> RunConfig:
    values: dict[str, Any] = load_run_file(args.config) if getattr(args, "config", None) else {}
    for flag, (name, _, _) in _FLAGS.items():
        raw = getattr(args, name, None)
        if raw is not None:
            values[name] = _coerce(name, raw, flag)
    for _, (name, _) in _SWITCHES.items():
        raw = getattr(args, name, None)
        if raw is not None:
            values[name] = raw
    for name in ("listen", "connect"):
        if getattr(args, name, None):
            values[name] = tuple(getattr(args, name))
    return replace(RunConfig(), **values) if values else RunConfig()


def config_to_argv(config: RunConfig) -> list[str]:
    """Flags that rebuild ``config`` in a child process (settings left at their defaults are omitted)."""
    default = RunConfig()
    argv: list[str] = []
    for flag, (name, _, _) in _FLAGS.items():
        value = getattr(config, name)
        if value is None or value == getattr(default, name):
            continue
        argv += [flag, ",".join(map(str, value)) if isinstance(value, tuple) else str(value)]
    for flag, (name, _) in _SWITCHES.items():
        if getattr(config, name) != getattr(default, name):
            argv.append(flag)
    for name in ("listen", "connect"):
        for endpoint in getattr(config, name):
            argv += [f"--{name}", endpoint]
    return argv


__all__ = ["ConfigError", "RunConfig", "add_run_arguments", "config_from_args", "config_to_argv", "parse_bytes"]
