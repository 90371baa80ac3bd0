"""`vogs-cp run`: start the broker and one agent process per CAV, drive the clock, gather outputs."""

from __future__ import annotations

import json
import logging
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import uuid
from dataclasses import dataclass, field, replace
from pathlib import Path

from vogs_cp import __version__, protocol
from vogs_cp.agents.bus import Bus
from vogs_cp.agents.config import RunConfig, config_to_argv
from vogs_cp.agents.plan import ResolvedRun, resolve_run
from vogs_cp.errors import VogsCpError
from vogs_cp.protocol import keys

log = logging.getLogger(__name__)

START_TIMEOUT_S = 120.0
FRAME_TIMEOUT_S = 300.0
STOP_TIMEOUT_S = 10.0
LOG_TAIL_LINES = 20
LOOKAHEAD = 1  # frames the clock may run ahead of the slowest ego
OUTPUTS = ("frames.jsonl", "summary.json", "links.jsonl", "tx.jsonl", "run.json", "scene.rrd", "egos", "logs", "keys",
           "rrd")


class LaunchError(VogsCpError):
    """The run could not start or a process it needs failed."""


@dataclass
class Child:
    name: str
    proc: subprocess.Popen
    log_path: Path
    critical: bool  # the run fails if it dies (broker, egos)
    reported: bool = False

    def tail(self) -> str:
        try:
            lines = self.log_path.read_text(errors="replace").splitlines()
        except OSError:
            return "(no log)"
        return "\n".join(lines[-LOG_TAIL_LINES:])


@dataclass
class Launch:
    config: RunConfig
    resolved: ResolvedRun
    out: Path
    run_id: str
    endpoint: str
    children: dict[str, Child] = field(default_factory=dict)
    bus: Bus | None = None
    stopping: bool = False
    departed: list[str] = field(default_factory=list)
    frames_wall_s: float | None = None  # from the first frame's start to the last frame's end


def _wait_port(host: str, port: int, *, timeout_s: float, child: Child) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if child.proc.poll() is not None:
            raise LaunchError(f"the broker exited with code {child.proc.returncode}:\n{child.tail()}")
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
            sock.settimeout(0.2)
            if sock.connect_ex((host, port)) == 0:
                return
        time.sleep(0.05)
    raise LaunchError(f"the broker did not listen on {host}:{port} within {timeout_s:.0f} s:\n{child.tail()}")


def _prepare_out(out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    for name in OUTPUTS:
        path = out / name
        if path.is_dir():
            shutil.rmtree(path)
        elif path.exists():
            path.unlink()
    (out / "logs").mkdir()


def _write_keys(out: Path, agents: tuple[str, ...]) -> Path:
    keys_dir = out / "keys"
    keys_dir.mkdir(exist_ok=True)
    registry = protocol.KeyRegistry()
    for agent in agents:
        private, public = protocol.generate_keypair()
        signer = protocol.Signer(agent, private)
        signer.save(keys_dir / f"{agent}.key")
        registry.add(agent, public)
    registry.save(keys_dir / "registry.json")
    return keys_dir


def _start(launch: Launch, name: str, argv: list[str], *, critical: bool) -> Child:
    log_path = launch.out / "logs" / f"{name}.log"
    handle = open(log_path, "wb")  # noqa: SIM115 - handed to the child
    env = dict(os.environ, PYTHONUNBUFFERED="1", OMP_NUM_THREADS=os.environ.get("OMP_NUM_THREADS", "1"))
    proc = subprocess.Popen([sys.executable, "-m", "vogs_cp", *argv], stdout=handle, stderr=subprocess.STDOUT,
                            stdin=subprocess.DEVNULL, env=env, start_new_session=True)
    handle.close()
    child = Child(name, proc, log_path, critical)
    launch.children[name] = child
    return child


def _check_children(launch: Launch) -> None:
    """A critical process that exits early fails the run; an agent that fails or is killed leaves it.

    An agent exits 0 only after its last frame, so exit code 0 is never a departure.
    """
    for child in launch.children.values():
        code = child.proc.poll()
        if code is None or child.reported or (code == 0 and child.name != "broker"):
            continue
        child.reported = True
        if child.critical:
            raise LaunchError(f"{child.name} exited with code {code}; the last lines of its log:\n{child.tail()}")
        log.warning("agent %s left the run (exit code %s); the run goes on without it", child.name, code)
        launch.departed.append(child.name)


def _stop_all(launch: Launch) -> None:
    alive = [c for c in launch.children.values() if c.proc.poll() is None]
    agents_first = sorted(alive, key=lambda c: c.name == "broker")
    for child in agents_first:
        try:
            os.killpg(child.proc.pid, signal.SIGTERM)
        except ProcessLookupError:
            continue
    deadline = time.monotonic() + STOP_TIMEOUT_S
    for child in agents_first:
        try:
            child.proc.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            log.warning("%s did not stop on SIGTERM; killing it", child.name)
            try:
                os.killpg(child.proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            child.proc.wait()


def _wait_for(launch: Launch, ready, *, timeout_s: float, what: str, on_event) -> None:
    deadline = time.monotonic() + timeout_s
    while not ready():
        if launch.stopping:
            raise KeyboardInterrupt
        _check_children(launch)
        left = deadline - time.monotonic()
        if left <= 0:
            raise LaunchError(f"timed out after {timeout_s:.0f} s waiting for {what}")
        event = launch.bus.next_event(min(left, 0.2))
        if event is not None:
            on_event(event)


def launch_run(config: RunConfig, *, progress: bool = True) -> Path:
    """Run a whole scenario; returns the output folder (frames.jsonl, summary.json, ...)."""
    from vogs_cp.agents.agent_cli import _agent_rerun
    from vogs_cp.agents.viz import finish_recording, parse_rerun_spec, start_rerun_service
    from vogs_cp.broker.zenoh_config import free_port, loopback_endpoint, make_config

    rerun_spec = parse_rerun_spec(_agent_rerun(config))
    resolved = resolve_run(config)
    out = Path(config.out)
    _prepare_out(out)
    port = free_port()
    endpoint = config.listen[0] if config.listen else loopback_endpoint(port)
    launch = Launch(config, resolved, out, f"r{uuid.uuid4().hex[:10]}", endpoint)
    wall_start = time.time()
    previous = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}

    def on_signal(signum, _frame):
        launch.stopping = True

    for sig in previous:
        signal.signal(sig, on_signal)
    service = None
    try:
        service = start_rerun_service(rerun_spec, log_path=out / "logs" / "rerun.log")
        _run(launch, make_config, port, progress)
    finally:
        if launch.bus is not None:
            launch.bus.close()
        _stop_all(launch)
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        if rerun_spec.mode != "none":
            finish_recording(rerun_spec.path if rerun_spec.mode == "save" else out / "scene.rrd")
        if service is not None and rerun_spec.mode == "serve":
            service.stop()
    if launch.stopping:
        raise KeyboardInterrupt
    _write_summary(launch, wall_s=time.time() - wall_start, frames_wall_s=launch.frames_wall_s)
    return out


def _run(launch: Launch, make_config, port: int, progress: bool) -> None:
    config, resolved, out = launch.config, launch.resolved, launch.out
    keys_dir = _write_keys(out, resolved.cavs) if config.sign else None
    broker_argv = ["broker", "--run", launch.run_id, "--clock", config.clock, "--channel", config.channel,
                   "--seed", str(config.seed), "--out", str(out), "--listen", launch.endpoint,
                   "--speed", str(config.speed)]
    for flag, value in (("--rate", config.rate_bps), ("--latency", config.latency_ms), ("--jitter", config.jitter_ms),
                        ("--loss", config.loss), ("--range", config.range_m), ("--queue-age", config.queue_age_ms)):
        if value is not None:
            broker_argv += [flag, str(value)]
    if config.shared_medium:
        broker_argv.append("--shared-medium")
    if config.zenoh_config:
        broker_argv += ["--zenoh-config", config.zenoh_config]
    broker = _start(launch, "broker", broker_argv, critical=True)
    host = "127.0.0.1" if "127.0.0.1" in launch.endpoint else launch.endpoint.split("/")[-1].rsplit(":", 1)[0]
    _wait_port(host, int(launch.endpoint.rsplit(":", 1)[1]), timeout_s=START_TIMEOUT_S, child=broker)

    t0_wall_ns = None
    agent_config = replace(config, data=resolved.data_root, scenario=resolved.scenario, split=resolved.split,
                           frames=resolved.n_frames, listen=(), connect=(launch.endpoint,),
                           encoder=resolved.encoder, fusion=resolved.fusion)
    base = config_to_argv(agent_config)
    if config.clock == "realtime":
        t0_wall_ns = time.time_ns() + int(15e9)  # room for every process to start and load
    for cav in resolved.cavs:
        argv = ["agent", "--cav", cav, "--run-id", launch.run_id, "--egos", ",".join(resolved.egos),
                "--peers", ",".join(resolved.cavs), "--recording-id", launch.run_id, *base]
        if keys_dir is not None:
            argv += ["--keys", str(keys_dir)]
        if t0_wall_ns is not None:
            argv += ["--t0-wall-ns", str(t0_wall_ns)]
        _start(launch, cav, argv, critical=cav in resolved.egos)
    run_json = {
        "run_id": launch.run_id,
        "zenoh_endpoint": launch.endpoint,
        "egos": list(resolved.egos),
        "ego": resolved.egos[0],
        "agents": {name: c.proc.pid for name, c in launch.children.items() if name != "broker"},
        "broker_pid": broker.proc.pid,
        "data": resolved.data_root,
        "scenario": resolved.scenario,
        "split": resolved.split,
        "frames": resolved.n_frames,
        "clock": config.clock,
    }
    (out / "run.json").write_text(json.dumps(run_json, indent=2))

    launch.bus = Bus(make_config(mode="client", connect=[launch.endpoint]), run=launch.run_id)
    alive: set[str] = set()
    done: dict[int, set[str]] = {}

    def on_event(event) -> None:
        if event.kind == "alive":
            agent = keys.parse("alive", event.key)["agent"]
            (alive.add if event.joined else alive.discard)(agent)
        elif event.kind == "stats":
            try:
                message = protocol.decode(event.payload)
            except protocol.ProtocolError:
                return
            if isinstance(message, protocol.Stats) and message.role == "ego":
                done.setdefault(message.frame, set()).add(message.agent)

    launch.bus.subscribe("stats")
    launch.bus.watch_alive()
    _wait_for(launch, lambda: set(resolved.cavs) <= alive, timeout_s=START_TIMEOUT_S,
              what=f"agents {', '.join(sorted(set(resolved.cavs) - alive))} to start", on_event=on_event)
    bar = _progress(resolved.n_frames, progress)
    t_first = time.monotonic()
    finished = 0  # frames every ego has closed

    def wait_done(frame: int) -> None:
        nonlocal finished
        _wait_for(launch, lambda: set(resolved.egos) <= done.get(frame, set()), timeout_s=FRAME_TIMEOUT_S,
                  what=f"the ego(s) to finish frame {frame}", on_event=on_event)
        done.pop(frame, None)
        finished += 1
        bar.update(1)

    for frame in range(resolved.n_frames):
        # Senders may run LOOKAHEAD frames ahead of the ego: they encode frame t + 1 while the ego
        # closes frame t. Each agent still handles its frames in order and a sender waits for the
        # ego's frame beacon (sent only after the ego closed the frame before), so the run stays
        # deterministic.
        if frame - LOOKAHEAD - 1 >= finished:
            wait_done(finished)
        if config.clock == "virtual":
            launch.bus.put("clock", protocol.encode(protocol.Clock(frame, frame * 100_000_000)))
    while finished < resolved.n_frames:
        wait_done(finished)
    bar.close()
    launch.frames_wall_s = time.monotonic() - t_first
    deadline = time.monotonic() + 60.0
    for name in resolved.cavs:
        child = launch.children[name]
        if child.proc.poll() is None:
            try:
                child.proc.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                log.warning("agent %s did not exit after the last frame", name)
    _check_children(launch)


def _progress(total: int, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc="frames", unit="frame", disable=not enabled, file=sys.stderr)


def _write_summary(launch: Launch, *, wall_s: float, frames_wall_s: float | None) -> None:
    from vogs_cp.agents.summary import build_summary

    summary = build_summary(launch.out, config=launch.config, resolved=launch.resolved, wall_s=wall_s,
                            frames_wall_s=frames_wall_s, run_id=launch.run_id, departed=launch.departed, version=__version__)
    (launch.out / "summary.json").write_text(json.dumps(summary, indent=2, sort_keys=True))
