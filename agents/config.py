"""Settings of a run: one frozen dataclass, filled from a TOML run file and then from flags.

``max_gaussians`` None means the encoder's own count: 25,600 for the LiDAR oracle (the paper's setting),
the checkpoint's anchors for the learned encoder, which keeps its N most opaque Gaussians when given
fewer and refuses more (``agents.launch.resolve``).

One flag table (``SETTINGS``) serves every place a setting travels: the flags of `vogs-cp run` and
`vogs-cp agent`, the TOML run file, the argv a child process is started with, the broker's argv
(the settings marked ``to_broker``), and the value parser of each `vogs-cp sweep` axis. The config is
validated once, in ``RunConfig.__post_init__``, wherever it is built, so the launcher and the agents
it starts cannot disagree on what is valid.
"""

from __future__ import annotations

import argparse
import re
import tomllib
from collections.abc import Callable
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any

from vogs_cp.broker.settings import DEFAULTS as BROKER_DEFAULTS
from vogs_cp.broker.settings import SHARED as BROKER_SETTINGS
from vogs_cp.protocol.codec_spec import CodecSpec
from vogs_cp.protocol.errors import ProtocolError
from vogs_cp.protocol.names import CODECS, DEFAULT_POLICY, POLICIES, PRECISIONS
from vogs_cp.scenarios.opv2v import COMM_RANGE_M, GT_MODES
from vogs_cp.settings import ConfigError, Setting, bounded, choice, named, parse_bytes


def parse_pose_noise(text: str, *, name: str = "--pose-noise") -> tuple[float, float]:
    """'0.2' -> (0.2, 0.2) (m and degrees alike), '0.2:0.5' or '0.2,0.5' -> (0.2, 0.5): sigmas on x, y and yaw.

    A sweep's list of values is comma-separated, so there one value reads 'M' or 'M:DEG'.
    """
    parts = re.split(r"[:,]", str(text))
    try:
        values = [float(v) for v in parts]
    except ValueError:
        values = []
    if len(values) not in (1, 2) or min(values) < 0:
        raise ConfigError(f"{name}: {text!r} is not 'M' or 'M:DEG' with non-negative sigmas (e.g. 0.2 or 0.2:0.5)")
    return (values[0], values[-1])


ENCODERS = ("auto", "oracle", "learned")
FUSIONS = ("auto", "single", "zero-shot", "learned")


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
    checkpoint: str | None = None  # of the learned encoder and fusion; None = the shipped one (agents/weights)
    codec: str = "f32"
    precision: str = "full"  # compact's precision preset (protocol.names.PRECISIONS): full or coarse
    budget: int | None = None  # bytes per frame an ego accepts from all senders together; None = unlimited
    selection: str = DEFAULT_POLICY  # lacks-rare-size: what the receiver cannot see, rare classes and large Gaussians first
    max_gaussians: int | None = None  # Gaussians per agent and frame; None = the encoder's own (module docstring)
    device: str = "auto"  # where the encoder and the fusion module run: auto (CUDA when present), cpu, cuda[:N]
    channel: str = BROKER_DEFAULTS["channel"]
    rate_bps: float | None = None
    latency_ms: float | None = None
    jitter_ms: float | None = None
    loss: float | None = None
    range_m: float | None = None  # channel range cutoff
    comm_range_m: float = COMM_RANGE_M  # OpenCOOD's communication range between CAVs
    gt: str = "surface"  # ground truth: "surface" (unobserved voxels empty) or "observed" (ray-cast visibility)
    queue_age_ms: float | None = None
    shared_medium: bool = False
    clock: str = BROKER_DEFAULTS["clock"]
    speed: float = BROKER_DEFAULTS["speed"]
    deadline_ms: float = 100.0
    start_grace_s: float = 1.0  # real-time clock: frame 0 this long after every agent has reported ready
    start_timeout_s: float = 300.0  # how long the launcher waits for every agent to report ready
    pose_noise: tuple[float, float] = (0.0, 0.0)  # sigma in m (x, y) and degrees (yaw)
    latency_compensation: bool = False
    shedding: bool = True  # real-time clock: a sender whose packets keep coming late takes 1 frame in k
    fallback: str = "auto"  # real-time clock: the checkpoint an agent that falls behind encodes with (agents/checkpoints.py)
    strict: bool = False  # stop at the first unreadable dataset file instead of leaving out what needs it
    sign: bool = True  # Ed25519 signatures on every message (--no-sign: off; the router's login stays)
    login: bool = True  # the router admits only the run's fresh Zenoh login (--no-login: anyone who reaches it)
    seed: int = BROKER_DEFAULTS["seed"]
    out: str = "runs/latest"
    rerun: str = "save"  # "save" = <out>/scene.rrd; "none", "spawn", "serve[:PORT]", "save:PATH"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    zenoh_config: str | None = None
    host_prefix: tuple[str, ...] = ()  # "NAME=COMMAND": start process NAME (a CAV id or "broker") through COMMAND

    def __post_init__(self) -> None:
        for f in fields(self):
            check_field(f.name, getattr(self, f.name))
        if not self.login and self.sign:
            raise ConfigError("--no-login needs --no-sign too: the run's signing keys travel with its login")
        try:
            self.codec_spec  # noqa: B018 - the spec's own rule: a precision preset needs a codec with those bits
        except ProtocolError:
            raise ConfigError(f"--precision {self.precision} sets compact's bits; --codec {self.codec} has none "
                              "(use --codec compact)") from None

    @property
    def codec_spec(self) -> CodecSpec:
        """The run's codec as one object (name and precision preset): what the senders encode with and the
        records name."""
        return CodecSpec(self.codec, self.precision)

    def host_prefixes(self) -> dict[str, list[str]]:
        """NAME -> the command words to start that process through (--host-prefix)."""
        import shlex

        return {name.strip(): shlex.split(command) for name, _, command in
                (item.partition("=") for item in self.host_prefix)}

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


def _check_device(flag: str, value: Any) -> None:
    if not re.fullmatch(r"auto|cpu|cuda(:\d+)?", value):
        raise ConfigError(f"{flag} must be auto, cpu or cuda[:N], got {value!r}")


def _check_pose_noise(flag: str, value: Any) -> None:
    if len(value) != 2 or not all(0 <= v < float("inf") for v in value):
        raise ConfigError(f"{flag} takes two non-negative sigmas 'M:DEG', got {value}")


def _check_host_prefix(flag: str, value: Any) -> None:
    for item in value:
        name, sep, command = item.partition("=")
        if not sep or not name.strip() or not command.strip():
            raise ConfigError(f"{flag}: {item!r} is not NAME=COMMAND (e.g. 941='ssh host-b')")


def check_field(name: str, value: Any, *, flag: str | None = None) -> None:
    """ConfigError, naming ``flag`` (default the setting's own), when ``value`` is not a valid value of ``name``."""
    check = FIELD_CHECKS.get(name)
    if check is not None:
        check(flag or _flag_of(name), value)


def read_setting(name: str, text: str, *, flag: str | None = None) -> Any:
    """A setting's value from its text, read and checked as `vogs-cp run` does (its SETTINGS row), the errors
    naming ``flag`` (a sweep axis's) instead of the run's flag."""
    setting = SETTINGS_BY_FIELD.get(name)
    if setting is not None:
        return setting.read(text, flag=flag)
    value = parse_setting(name, text, where=flag)
    check_field(name, value, flag=flag)
    return value


def _flag_of(name: str) -> str:
    setting = SETTINGS_BY_FIELD.get(name)
    if setting is not None:
        return setting.flag
    switch = next((flag for flag, (field_name, _, _) in SWITCHES.items() if field_name == name), None)
    return switch or f"--{name.replace('_', '-')}"


def _presets() -> str:
    """compact's precision presets with their bits, from their one home (protocol.names.PRECISIONS)."""
    return "; ".join(f"{name} ({', '.join(f'{k} {v}' for k, v in bits.items()) or 'the codec defaults'})"
                     for name, bits in PRECISIONS.items())


_BROKER = {s.field: s for s in BROKER_SETTINGS}  # the broker's rows (broker/settings.py), placed below

SETTINGS: tuple[Setting, ...] = (
    Setting("--data", "data", str, "dataset root in the OPV2V layout (default: the embedded synthetic town)"),
    Setting("--scenario", "scenario", str, "scenario name (default: the first)"),
    Setting("--split", "split", str, "split holding the scenario (train, validate, test)"),
    Setting("--frames", "frames", int, "number of frames to run (default: all)", check=bounded(low=1, strict=False)),
    Setting("--ego", "ego", str, "ego CAV id, a comma list, or 'all' (default: the scenario's ego)"),
    Setting("--cavs", "cavs", int, "use only the first K CAVs", check=bounded(low=1, strict=False)),
    Setting("--encoder", "encoder", str, f"image-to-Gaussian encoder: {', '.join(ENCODERS)}",
            check=choice(*ENCODERS)),
    Setting("--fusion", "fusion", str, f"fusion at the ego: {', '.join(FUSIONS)}", check=choice(*FUSIONS)),
    Setting("--ckpt", "checkpoint", str,
            "checkpoint of the learned encoder and fusion: a `vogs-cp train` output, or the name of one shipped "
            "beside the default (`fast`: half the Gaussians, for live runs on few cores; `large`: a larger "
            "3-block encoder); default: the shipped one"),
    Setting("--codec", "codec", str, f"wire codec: {', '.join(CODECS)}", check=choice(*CODECS)),
    Setting("--precision", "precision", str,
            f"compact's precision preset: {_presets()} (default full; coarse: about 20 %% fewer bytes per "
            "Gaussian, more Gaussians under a budget)", check=choice(*PRECISIONS)),
    Setting("--budget", "budget", named(parse_bytes, "--budget"),
            "bytes per frame an ego accepts from all senders (300KB, 20KiB, 1MB; default none: unlimited)",
            check=bounded(low=0, strict=False, what=" (bytes)")),
    Setting("--selection", "selection", str, f"budgeted selection policy: {', '.join(POLICIES)} (default {DEFAULT_POLICY})",
            check=choice(*POLICIES)),
    Setting("--max-gaussians", "max_gaussians", int,
            "Gaussians per agent and frame (default: the encoder's own, 25600 for the oracle, the checkpoint's for "
            "learned; fewer keeps the most opaque)", check=bounded(low=1, strict=False)),
    Setting("--device", "device", str, "where the encoder and fusion run: auto (CUDA when present), cpu, cuda[:N]",
            check=_check_device),
    _BROKER["channel"], _BROKER["rate_bps"], _BROKER["latency_ms"], _BROKER["jitter_ms"], _BROKER["loss"],
    _BROKER["range_m"],
    Setting("--comm-range", "comm_range_m", float, f"communication range between CAVs in m (default {COMM_RANGE_M:g})",
            check=bounded(low=0, strict=True, what=" (m)")),
    Setting("--gt", "gt", str, "ground truth: surface (unobserved voxels are empty; default) or observed (LiDAR "
            "ray-cast visibility, unobserved voxels unknown and not scored)", check=choice(*GT_MODES)),
    _BROKER["queue_age_ms"], _BROKER["clock"], _BROKER["speed"],
    Setting("--deadline", "deadline_ms", float,
            "fusion deadline after capture in ms of simulated time (default one frame, 100): a packet arriving "
            "later is late; under the real-time clock the ego closes the frame then, and work that cannot meet it "
            "is dropped where it stands (docs/RUNTIME.md)", check=bounded(low=0, strict=True, what=" (ms)")),
    Setting("--start-grace", "start_grace_s", float,
            "real-time clock: wall seconds from every agent reporting ready to frame 0's capture (default 1)",
            check=bounded(low=0, strict=False, what=" (s)")),
    Setting("--start-timeout", "start_timeout_s", float,
            "seconds the launcher waits for every agent to report ready (loading models, compiling kernels; "
            "default 300); the error names each agent that was not and the step it was at",
            check=bounded(low=0, strict=True, what=" (s)")),
    Setting("--fallback", "fallback", str,
            "real-time clock: the checkpoint an agent encodes with (an ego: and fuses with) while its own work keeps "
            "missing its deadline, before a sender skips frames; it goes back once in time: auto (`fast` when the "
            "run has the learned encoder on the shipped default checkpoint; default), none, or a checkpoint as "
            "--ckpt takes (docs/RUNTIME.md)"),
    Setting("--pose-noise", "pose_noise", named(parse_pose_noise, "--pose-noise"),
            "pose noise sigmas 'M:DEG' (or 'M,DEG') on x, y and yaw", check=_check_pose_noise),
    _BROKER["seed"],
    Setting("--out", "out", str, "output folder (default runs/latest)"),
    Setting("--rerun", "rerun", str, "save (to <out>/scene.rrd), save:PATH.rrd, spawn, serve[:PORT], none"),
    Setting("--zenoh-config", "zenoh_config", str, "Zenoh JSON5 config file", to_broker=True),
)
assert set(_BROKER) <= {s.field for s in SETTINGS}, "every row the broker shares is a row of the run's table"
SETTINGS_BY_FIELD: dict[str, Setting] = {s.field: s for s in SETTINGS}
# field -> its check (flag, value): every setting validated once, in RunConfig.__post_init__, wherever one is built
FIELD_CHECKS: dict[str, Callable[[str, Any], None]] = {
    **{s.field: s.check for s in SETTINGS if s.check is not None}, "host_prefix": _check_host_prefix}
# switch -> (field, the value it sets, help)
SWITCHES: dict[str, tuple[str, bool, str]] = {
    "--shared-medium": ("shared_medium", True, "senders within range share one channel rate"),
    "--latency-compensation": ("latency_compensation", True, "use late packets in the next frame, ego-motion compensated"),
    "--no-sign": ("sign", False, "switch Ed25519 signatures off (the router still admits only the run's login)"),
    "--no-login": ("login", False, "let any client that reaches the router into the run (loudly: anyone on this "
                                   "machine could then publish)"),
    "--no-shedding": ("shedding", False, "real-time clock: every sender encodes every frame even while its packets "
                                         "come late (default: such a sender takes 1 frame in k, interleaved with the "
                                         "other senders, docs/RUNTIME.md)"),
    "--strict": ("strict", True, "stop at the first dataset file that cannot be read (default: leave out the CAV's "
                                 "part in that frame, with a warning, counted in summary.json's skipped_inputs)"),
}
_BROKER_SWITCHES = ("--shared-medium",)
_ENDPOINTS = ("listen", "connect", "host_prefix")  # repeatable flags


# --help shows the settings in these groups, in this order (every field of SETTINGS and SWITCHES is in one)
HELP_GROUPS: dict[str, tuple[str, ...]] = {
    "data": ("data", "scenario", "split", "frames", "ego", "cavs", "gt", "strict"),
    "models": ("encoder", "fusion", "checkpoint", "max_gaussians", "device"),
    "communication": ("codec", "precision", "budget", "selection", "comm_range_m", "pose_noise",
                      "latency_compensation"),
    "channel": ("channel", "rate_bps", "latency_ms", "jitter_ms", "loss", "range_m", "queue_age_ms", "shared_medium"),
    "clock": ("clock", "speed", "deadline_ms", "start_grace_s", "start_timeout_s", "shedding", "fallback", "seed"),
    "outputs": ("out", "rerun"),
    "network and security": ("zenoh_config", "sign", "login", "listen", "connect", "host_prefix"),
}


def _with_default(text: str, name: str) -> str:
    """A help text with its RunConfig default, unless it says it already (or the default is "nothing")."""
    default = next(f.default for f in fields(RunConfig) if f.name == name)
    if "default" in text or default is None or default is False or default == ():
        return text
    shown = ":".join(f"{v:g}" for v in default) if isinstance(default, tuple) else default
    return f"{text} (default {shown})"


def add_run_arguments(parser: argparse.ArgumentParser, *, agent: bool = False) -> None:
    """Every run setting as a flag, in HELP_GROUPS; ``agent``: without the launcher's own (--listen, --host-prefix)."""
    parser.add_argument("--config", metavar="FILE.toml", help="TOML run file with the same settings (flags override it)")
    groups = {name: parser.add_argument_group(name) for name in HELP_GROUPS}
    group_of = {f: groups[name] for name, members in HELP_GROUPS.items() for f in members}
    for s in SETTINGS:
        group_of[s.field].add_argument(s.flag, dest=s.field, default=None, metavar=s.field.split("_")[0].upper(),
                                       help=_with_default(s.help, s.field))
    for flag, (name, value, text) in SWITCHES.items():
        group_of[name].add_argument(flag, dest=name, action="store_const", const=value, default=None, help=text)
    network = groups["network and security"]
    if not agent:
        network.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                             help="Zenoh endpoint the router listens on (default tcp/127.0.0.1 on a free port)")
    network.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                         help="Zenoh endpoint to connect to (another host's router)")
    if not agent:
        network.add_argument("--host-prefix", action="append", default=None, metavar="NAME=COMMAND",
                             help="start process NAME (a CAV id, or broker) through COMMAND, e.g. 941='ssh host-b' or "
                                  "broker='ip netns exec ns-b' (repeatable; see docs/usage.md, several hosts)")


RUN_MARKER = "run.json"  # what a run's folder holds from its start: a folder with it is a previous run's


def is_run_folder(path: Path) -> bool:
    """Whether ``path`` is a run's folder: its run.json or its summary.json (which a run that failed while starting
    still writes) names a run_id."""
    import json

    for name in (RUN_MARKER, "summary.json"):
        try:
            marker = json.loads((Path(path) / name).read_text())
        except (OSError, ValueError):
            continue
        if isinstance(marker, dict) and isinstance(marker.get("run_id"), str):
            return True
    return False


def check_out_folder(path: str | Path, *, force: bool = False) -> Path:
    """``--out``: a folder this process can write (created if missing). Refused: a file, a read-only place,
    ``/`` or the home folder, and (without ``force``) a non-empty folder that is not a previous run's (no
    ``run.json``): a run replaces the files it writes, and nothing of the user's may be among them."""
    import os

    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ConfigError(f"--out: {path} is a file, not a folder")
    resolved = path.expanduser().resolve()
    if resolved in (Path(resolved.anchor), Path.home().resolve()):
        what = "the root folder" if resolved == Path(resolved.anchor) else "your home folder"
        raise ConfigError(f"--out: {path} is {what}; give a folder of its own (e.g. runs/demo)")
    if path.is_dir() and not force and not is_run_folder(path) and any(p.name != ".DS_Store" for p in path.iterdir()):
        raise ConfigError(f"--out: {path} is not empty and holds no previous run ({RUN_MARKER}); give a new or empty "
                          "folder, or --force to write into it (only the files a run writes are replaced)")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"--out: cannot create {path} ({exc.strerror or exc})") from None
    if not os.access(path, os.W_OK | os.X_OK):
        raise ConfigError(f"--out: {path} is not writable")
    return path


def parse_setting(name: str, value: Any, *, where: str | None = None) -> Any:
    """A value of field ``name`` from a flag's text or a run file's value; errors name ``where`` (or the flag)."""
    if name not in {f.name for f in fields(RunConfig)}:
        raise ConfigError(f"unknown setting {name!r} in the run file")
    setting = SETTINGS_BY_FIELD.get(name)
    if setting is not None:
        return setting.value_of(value, flag=where)
    if name in _ENDPOINTS:
        return tuple(value if isinstance(value, list) else [value])
    if isinstance(value, bool):
        return value
    raise ConfigError(f"{where or name}: {value!r} is not a valid value")


def load_run_file(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"run file {path} does not exist") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"run file {path} is not valid TOML: {exc}") from None
    table = data.get("run", data)
    return {name.replace("-", "_"): parse_setting(name.replace("-", "_"), v, where=f"{path}: {name}")
            for name, v in table.items()}


def config_from_args(args: argparse.Namespace) -> RunConfig:
    values: dict[str, Any] = load_run_file(args.config) if getattr(args, "config", None) else {}
    for s in SETTINGS:
        raw = getattr(args, s.field, None)
        if raw is not None:
            values[s.field] = parse_setting(s.field, raw)
    for name, _, _ in SWITCHES.values():
        raw = getattr(args, name, None)
        if raw is not None:
            values[name] = raw
    for name in _ENDPOINTS:
        if getattr(args, name, None):
            values[name] = tuple(getattr(args, name))
    return replace(RunConfig(), **values) if values else RunConfig()


def _flag_text(value: Any) -> str:
    return ":".join(map(str, value)) if isinstance(value, tuple) else str(value)


def config_to_argv(config: RunConfig) -> list[str]:
    """Flags that rebuild ``config`` in a child process (settings left at their defaults are omitted)."""
    default = RunConfig()
    argv: list[str] = []
    for s in SETTINGS:
        value = getattr(config, s.field)
        if value is not None and value != getattr(default, s.field):
            argv += [s.flag, _flag_text(value)]
    for flag, (name, _, _) in SWITCHES.items():
        if getattr(config, name) != getattr(default, name):
            argv.append(flag)
    for name in _ENDPOINTS:
        for endpoint in getattr(config, name):
            argv += [f"--{name}", endpoint]
    return argv


def broker_argv(config: RunConfig) -> list[str]:
    """The settings of ``config`` that the broker takes (``to_broker``), as its flags; unset ones are omitted."""
    argv: list[str] = []
    for s in SETTINGS:
        value = getattr(config, s.field)
        if s.to_broker and value is not None:
            argv += [s.flag, _flag_text(value)]
    for flag in _BROKER_SWITCHES:
        name, value, _ = SWITCHES[flag]
        if getattr(config, name) == value:
            argv.append(flag)
    return argv


__all__ = [
    "SETTINGS",
    "ConfigError",
    "RunConfig",
    "Setting",
    "add_run_arguments",
    "broker_argv",
    "config_from_args",
    "config_to_argv",
    "parse_bytes",
    "parse_pose_noise",
    "parse_setting",
]
