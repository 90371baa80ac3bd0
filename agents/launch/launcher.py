"""`vogs-cp run`: start the broker and one agent process per CAV, drive the clock, gather outputs."""

from __future__ import annotations

import faulthandler
import json
import logging
import os
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import time
import uuid
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

from vogs_cp import protocol
from vogs_cp.agents.config import RUN_MARKER, RunConfig, broker_argv, config_to_argv
from vogs_cp.agents.launch.children import log_tail, spawn, stop_processes
from vogs_cp.agents.launch.cputime import CpuMeter
from vogs_cp.agents.launch.forked import ForkedProcess, forking, spawn_forked
from vogs_cp.agents.launch.resolve import ResolvedRun, resolve_run
from vogs_cp.agents.launch.summary import build_summary
from vogs_cp.agents.recording import (
    SCENE_FILE,
    finish_recording,
    parse_rerun_spec,
    resolve_rerun,
    start_rerun_service,
)
from vogs_cp.agents.records import (
    EGOS_DIR,
    FRAMES_FILE,
    INPUTS_FILE,
    SUMMARY_FILE,
    TX_FILE,
    OutputError,
    write_summary,
)
from vogs_cp.agents.runtime.pacing import capture_time_ns
from vogs_cp.agents.runtime.session import SESSION_LOST_EXIT, Bus
from vogs_cp.agents.runtime.stall import StallWatch
from vogs_cp.broker.link_stats import LINKS_FILE
from vogs_cp.errors import VogsCpError
from vogs_cp.final_counts import read_final_counts
from vogs_cp.lifeline import END_ROLE, STOP_SIGNALS, TICKED_ROLE
from vogs_cp.protocol import keys
from vogs_cp.protocol.names import REALTIME, VIRTUAL

log = logging.getLogger(__name__)

FRAME_TIMEOUT_S = 300.0
STOP_TIMEOUT_S = 10.0
END_WAIT_S = 5.0  # how long the launcher waits, after telling the run's end, for the broker to close its router
END_AGAIN_S = 1.0  # the end told again this often while the broker has not closed (it closes within ms of it)
LATE_CONTROL = "late_control"  # Stats counters "late_control/<kind>": the run's own messages outside the window
START_ROLE = "start"  # the launcher's Stats that fixes frame 0's wall time (real-time clock)
LOOKAHEAD = 1  # frames the clock may run ahead of the slowest ego
EXIT_GRACE_S = 2.0  # an agent that exits 0 is judged this long after: its last Stats may still be on the way
SECRETS_PARENT_ENV = "VOGS_CP_SECRETS_DIR"  # where a run's private credentials folder is made (default: runtime dir)
# what a run writes into its folder (an earlier run's are removed first); README "What a run does" lists them
OUTPUTS = (FRAMES_FILE, SUMMARY_FILE, TX_FILE, LINKS_FILE, INPUTS_FILE, RUN_MARKER, SCENE_FILE, EGOS_DIR, "logs", "keys",
           "scene.parts")


class LaunchError(VogsCpError):
    """The run could not start or a process it needs failed."""


@dataclass
class Child:
    name: str
    proc: subprocess.Popen | ForkedProcess
    log_path: Path
    critical: bool  # the run fails if it dies (broker, egos)
    reported: bool = False
    exited_at: float | None = None  # monotonic time its exit with code 0 was first seen before its last frame
    paused_since: float | None = None  # monotonic time it was seen stopped by a signal (None: running)
    paused_for_s: float = 0.0  # seconds it was paused before, in all

    def tail(self) -> str:
        return log_tail(self.log_path)

    def last_line(self) -> str:
        """The last line the process wrote (its error message, or a traceback's last line)."""
        lines = [line for line in self.tail().splitlines() if line.strip()]
        return lines[-1].strip() if lines else "(nothing in its log)"


@dataclass
class Launch:
    config: RunConfig
    resolved: ResolvedRun
    out: Path
    run_id: str
    endpoint: str
    children: dict[str, Child] = field(default_factory=dict)
    secrets: RunSecrets | None = None
    rejoin: dict[str, str] = field(default_factory=dict)  # sender -> the command that restarts it mid-run
    heard: _Progress | None = None
    say: Callable[[str], None] = lambda text: None  # the stages of the run, for the terminal
    bus: Bus | None = None
    stopping: bool = False
    departed: list[str] = field(default_factory=list)
    frames_wall_s: float | None = None  # from the first frame's start to the last frame's end
    cpu_ms_per_frame: dict[str, float] | None = None  # process -> its CPU per frame over the frames (cputime)


def _await_broker(launch: Launch) -> None:
    """Wait until the broker listens (its agents start meanwhile: they load their models while it comes up)."""
    from vogs_cp.broker.zenoh_config import ZenohConfigError, wait_until_listening

    broker = launch.children["broker"]

    def exited() -> str | None:
        code = broker.proc.poll()
        return None if code is None else f"the broker exited with code {code}:\n{broker.tail()}"

    try:
        listening = wait_until_listening([launch.endpoint], timeout_s=launch.config.start_timeout_s, gave_up=exited)
    except ZenohConfigError as exc:
        raise LaunchError(str(exc)) from None
    if not listening:
        raise LaunchError(f"the broker did not listen on {launch.endpoint} within {launch.config.start_timeout_s:.0f} s "
                          f"(--start-timeout):\n{broker.tail()}")


# inside its folders a run writes only these (nothing else there is removed: a user's keys/ or logs/ survive)
RUN_FILES_IN = {"logs": "*.log", "egos": "*.json", "keys": "registry.json", "scene.parts": "*.rrd"}
RUN_FILES_IN_LOGS_TOO = "*.counts.json"  # final_counts: a stale one would stand for a process that wrote none


def _prepare_out(out: Path) -> None:
    """Remove what an earlier run wrote into ``out`` (the files it writes, never a folder with what else is in
    it: `check_out_folder` refused a folder that is not a run's, unless --force). A run that fails while
    starting still leaves its summary.json, which marks the folder as a run's (`config.is_run_folder`)."""
    out.mkdir(parents=True, exist_ok=True)
    for name in OUTPUTS:
        path = out / name
        if path.is_dir():
            for stale in path.glob(RUN_FILES_IN[name]) if name in RUN_FILES_IN else ():
                if stale.is_file():
                    stale.unlink()
        elif path.exists():
            path.unlink()
    (out / "logs").mkdir(exist_ok=True)
    for stale in (out / "logs").glob(RUN_FILES_IN_LOGS_TOO):
        stale.unlink()


@dataclass
class RunSecrets:
    """A run's credentials, in a private folder (0700, files 0600) that lives only as long as the run: each
    process gets its own through an inherited file descriptor; only the public registry goes into <out>."""

    folder: Path
    registry: Path  # <out>/keys/registry.json, public keys only
    zenoh_users: Path  # the router's user:password file, one login per identity
    credentials: dict[str, protocol.Credentials]  # identity -> its credentials

    @staticmethod
    def create(out: Path, run_id: str, agents: tuple[str, ...]) -> RunSecrets:
        import tempfile

        from vogs_cp.protocol.credentials import new_credentials, new_zenoh_login, write_credentials
        from vogs_cp.protocol.signing import write_private

        parent = _secrets_parent()
        _remove_stale_secrets(parent)
        folder = Path(tempfile.mkdtemp(prefix=f"vogs-cp-{run_id}-", dir=parent))
        (folder / LAUNCHER_PID_FILE).write_text(f"{socket.gethostname()} {os.getpid()}")
        creds = {}
        for identity in (*agents, protocol.LAUNCHER_ID, protocol.BROKER_ID):  # a Zenoh login of its own each
            user, password = new_zenoh_login(run_id, identity)
            creds[identity] = new_credentials(identity, zenoh_user=user, zenoh_password=password)
        registry = protocol.KeyRegistry({i: c.signer.public_key for i, c in creds.items()})
        for identity, c in creds.items():
            write_credentials(folder / f"{identity}.json", c)  # for `vogs-cp agent --rejoin --secrets-file`
        users = folder / "zenoh-users.txt"
        write_private(users, "".join(f"{c.zenoh_user}:{c.zenoh_password}\n" for c in creds.values()))
        (out / "keys").mkdir(exist_ok=True)
        registry.save(out / "keys" / "registry.json")
        return RunSecrets(folder, out / "keys" / "registry.json", users, creds)

    def remove(self) -> None:
        shutil.rmtree(self.folder, ignore_errors=True)


LAUNCHER_PID_FILE = "launcher.pid"  # in a run's private folder: a folder whose launcher is gone is stale


def _secrets_parent() -> str:
    """Where a run's private folder goes: $VOGS_CP_SECRETS_DIR, else a memory filesystem ($XDG_RUNTIME_DIR,
    /dev/shm), else the temporary folder with a warning: the keys and the router's password then lie on a
    disk until the run ends (and after it, if it is killed)."""
    import tempfile

    for parent in (os.environ.get(SECRETS_PARENT_ENV), os.environ.get("XDG_RUNTIME_DIR"), "/dev/shm"):
        if parent and os.path.isdir(parent) and os.access(parent, os.W_OK | os.X_OK):
            return parent
    fallback = tempfile.gettempdir()
    log.warning("no memory filesystem for the run's private keys (no XDG_RUNTIME_DIR, no /dev/shm): they go to %s, "
                "on a disk; set %s to a tmpfs folder to keep them off it", fallback, SECRETS_PARENT_ENV)
    return fallback


def _remove_stale_secrets(parent: str) -> None:
    """Private folders of earlier runs whose launcher died without removing them (SIGKILL): removed now."""
    here = socket.gethostname()
    for folder in Path(parent).glob("vogs-cp-r*-*"):
        try:
            host, pid_text = (folder / LAUNCHER_PID_FILE).read_text().split()
            pid = int(pid_text)
        except (OSError, ValueError):
            continue  # not ours, or still being made
        if host != here:
            continue  # another host's launcher (a shared secrets folder): its pids mean nothing here
        if pid != os.getpid() and not _pid_alive(pid):
            shutil.rmtree(folder, ignore_errors=True)
            log.info("removed the private folder %s of a run whose launcher (pid %d) is gone", folder, pid)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _start(launch: Launch, name: str, argv: list[str], *, critical: bool) -> Child:
    """Start one process; with secrets, it gets its own credentials on an inherited descriptor."""
    log_path = launch.out / "logs" / f"{name}.log"
    prefix = launch.config.host_prefixes().get(name, [])
    fds = ()
    if launch.secrets is not None:
        from vogs_cp.protocol.credentials import pipe_with

        identity = protocol.BROKER_ID if name == "broker" else name
        if launch.config.sign:  # the registry switches the signatures on; the login (in the credentials) stays
            argv = [*argv, "--registry", str(launch.secrets.registry)]
        if prefix:  # through ssh and the like no descriptor passes: the file, on the hosts' shared filesystem
            argv += ["--secrets-file", str(launch.secrets.folder / f"{identity}.json")]
        else:
            fds = (pipe_with(launch.secrets.credentials[identity].to_json()),)
            argv += ["--secrets-fd", str(fds[0])]
    try:
        if name == "broker" or prefix or not forking():
            proc = spawn(argv, log_path=log_path, pass_fds=fds, prefix=prefix)
        else:  # a local agent: forked with its imports done (agents/launch/forked.py)
            try:
                proc = spawn_forked(argv, log_path=log_path, pass_fds=fds)
            except (OSError, EOFError) as exc:  # no fork server (its socket's folder, a server that died)
                log.warning("agent %s: the fork server could not start it (%s): it starts on its own", name, exc)
                proc = spawn(argv, log_path=log_path, pass_fds=fds)
        child = Child(name, proc, log_path, critical)
    finally:
        for fd in fds:
            os.close(fd)
    launch.children[name] = child
    return child


def _check_children(launch: Launch, *, final: bool = False) -> None:
    """A process that exits with an error fails the run, with its last line; one killed by a signal is a
    recorded fault: a sender leaves the run and the run goes on, while the broker or an ego cannot be missed.

    An agent exits 0 only after its last frame, so exit code 0 is never a departure (but the broker's is); one
    stopped by SIGTERM, SIGINT or SIGHUP before its last frame exits 128 + the signal, which counts as the signal.
    """
    _watch_paused(launch)
    for child in launch.children.values():
        code = child.proc.poll()
        if code is None or child.reported:
            continue
        if code == 0 and child.name != "broker":
            if not _left_early(launch, child, final=final):
                continue
            child.reported = True
            where = f"(its log: {child.log_path})"
            through = {} if launch.heard is None else (launch.heard.closed_through if child.critical
                                                       else launch.heard.sent_through)
            last = through.get(child.name, -1)
            if child.critical:
                raise LaunchError(f"{_title(child.name)} exited with code 0 before its last frame (the last it "
                                  f"finished: {last}): {child.last_line()} {where}")
            log.warning("agent %s exited with code 0 after frame %d, before the run's last frame: it left the run "
                        "%s", child.name, last, where)
            launch.departed.append(child.name)
            continue
        child.reported = True
        where = f"(its log: {child.log_path})"
        if child.name != "broker" and code - 128 in {int(s) for s in STOP_SIGNALS}:
            code = -(code - 128)  # stopped by that signal: as if killed by it
        if code == SESSION_LOST_EXIT and child.name != "broker":  # its log says why (a pause past Zenoh's lease)
            raise LaunchError(f"{_title(child.name)} lost its session to the Zenoh router and stopped (exit code "
                              f"{code}) {where}{_paused_note(launch)}")
        if code > 0 or child.name == "broker" and code == 0:
            raise LaunchError(f"{_title(child.name)} failed with exit code {code}: {child.last_line()} {where}"
                              f"{_paused_note(launch)}")
        signame = signal.Signals(-code).name if -code in signal.Signals._value2member_map_ else f"signal {-code}"
        if child.critical:
            raise LaunchError(f"{_title(child.name)} was killed by {signame} {where}{_paused_note(launch)}")
        log.warning("agent %s was killed by %s and left the run; the run goes on without it", child.name, signame)
        launch.departed.append(child.name)


def _process_state(pid: int) -> str | None:
    """The process's state letter from /proc (Linux; None elsewhere or once it is gone): T is stopped."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return None


def _watch_paused(launch: Launch) -> None:
    """A process of the run stopped by a signal (SIGSTOP, SIGTSTP, a debugger) is named when it is seen paused
    and when it goes on, so that a run that then stalls, or whose peers then leave it (a pause past Zenoh's
    10 s lease ends its session), says which process was paused and for how long."""
    now = time.monotonic()
    for child in launch.children.values():
        paused = _process_state(child.proc.pid) in ("T", "t")
        if paused and child.paused_since is None:
            child.paused_since = now
            log.warning("%s is paused (stopped by a signal): the run waits for it", _title(child.name))
        elif not paused and child.paused_since is not None:
            log.warning("%s goes on after %.1f s paused", _title(child.name), now - child.paused_since)
            child.paused_for_s += now - child.paused_since
            child.paused_since = None


def _paused_note(launch: Launch) -> str:
    """"; paused: agent 941 for 12 s" for the processes paused now or before (a failure's reason)."""
    now = time.monotonic()
    spans = {c.name: c.paused_for_s + (now - c.paused_since if c.paused_since is not None else 0.0)
             for c in launch.children.values()}
    named = [f"{_title(n)} for {t:.0f} s" + (" (still paused)" if launch.children[n].paused_since else "")
             for n, t in spans.items() if t > 0]
    return f"; paused: {', '.join(named)}" if named else ""


def _left_early(launch: Launch, child: Child, *, final: bool = False) -> bool:
    """Whether an agent that exited with code 0 did so before its part of the run was over: the launcher has
    not heard its sender Stats of the run's last frame (an ego: its Stats of every frame). An agent ends with
    0 only after that, and its last Stats may still be on the way when its exit is seen, so it is judged
    ``EXIT_GRACE_S`` after the exit (``final``: after the run's last frame, when every Stats is in)."""
    heard, last = launch.heard, launch.resolved.n_frames - 1
    if heard is None:  # before the frames: an agent has no reason to end
        return True
    through = heard.closed_through if child.name in launch.resolved.egos else heard.sent_through
    done = through.get(child.name, -1) >= last
    if done:
        return False
    child.exited_at = child.exited_at or time.monotonic()
    return final or time.monotonic() - child.exited_at >= EXIT_GRACE_S


def _title(name: str) -> str:
    return "the broker" if name == "broker" else f"agent {name}"


def _end_run(launch: Launch, *, complete: bool) -> None:
    """Tell every process of the run that it is over (a Stats of role ``END_ROLE`` on ``stats/launcher``, signed
    like the start), then wait up to ``END_WAIT_S`` for the broker to close its router (it writes its totals and
    counts first): a broker or agent started through ``--host-prefix`` (ssh) is out of reach of the stop by pid
    that follows, so it stops on this (or on the launcher's token going), and the summary still reads its files."""
    login = None if launch.secrets is None or not launch.config.sign else launch.secrets.credentials[protocol.LAUNCHER_ID]
    end = protocol.Stats(protocol.LAUNCHER_ID, 0, END_ROLE, {"complete": float(complete)})
    data = protocol.encode(end, signer=login.signer if login else None)
    try:
        launch.bus.put("stats", data, agent=protocol.LAUNCHER_ID)
        deadline = time.monotonic() + END_WAIT_S
        again = time.monotonic() + END_AGAIN_S
        while launch.bus.has_router() and time.monotonic() < deadline:
            if time.monotonic() >= again:  # a broker not yet subscribed missed it (a run that failed at its start)
                launch.bus.put("stats", data, agent=protocol.LAUNCHER_ID)
                again = time.monotonic() + END_AGAIN_S
            time.sleep(0.02)
    except Exception:  # noqa: BLE001 - a session already broken: the stop by pid and the token's going remain
        log.debug("could not tell the run's end", exc_info=True)
        return
    if launch.bus.has_router():
        log.warning("the broker did not close its router within %.0f s of the run's end", END_WAIT_S)


def _stop_all(launch: Launch) -> None:
    """Agents first, the broker last: SIGTERM to each process group, SIGKILL after the grace period."""
    ordered = sorted(launch.children.values(), key=lambda c: c.name == "broker")
    stop_processes([(c.name, c.proc) for c in ordered], sig=signal.SIGTERM, timeout_s=STOP_TIMEOUT_S)


def _agent_step(child: Child) -> str:
    """The start-up step an agent's log says it is at (``agent X step: ...``), else its last line."""
    steps = [line.split(" step: ", 1)[1].strip() for line in child.tail().splitlines() if " step: " in line]
    if steps:
        return steps[-1]
    return f"no step logged yet (its last line: {child.last_line()})"


def _not_ready(launch: Launch, alive: set[str]) -> str:
    """What the launcher says when agents are not ready: each one and the step it is at (and the broker, which
    listens before it has subscribed)."""
    missing = [c for c in launch.resolved.cavs if c not in alive]
    said = [f"agent {c} at: {_agent_step(launch.children[c])} (its log: {launch.children[c].log_path})"
            for c in missing if c in launch.children]
    if protocol.BROKER_ID not in alive and (broker := launch.children.get("broker")) is not None:
        said.insert(0, f"the broker listens but has not said it is subscribed (its log: {broker.log_path})")
    return "; ".join(said)


def _report_launcher_stall(launch: Launch, watch: StallWatch, waited: float,
                           explain: Callable[[], str] | None) -> None:
    """One line on the terminal (what the launcher waits for, and where each agent is); the threads' stacks go
    to logs/launcher-stacks.log, never onto the terminal, where they read like a crash."""
    stacks = launch.out / "logs" / "launcher-stacks.log"
    if watch.warnings == 1:
        with open(stacks, "a") as handle:
            faulthandler.dump_traceback(file=handle, all_threads=True)
    where = f"; {explain()}" if explain is not None else ""
    log.warning("still waiting after %.0f s for %s%s (the launcher's threads: %s)", waited, watch.what, where, stacks)


def _wait_for(launch: Launch, ready, *, timeout_s: float, what: str, on_event,
              explain: Callable[[], str] | None = None) -> None:
    watch = StallWatch(what)
    deadline = watch.start_s + timeout_s
    while not ready():
        if launch.stopping:
            log.warning("interrupted after %.0f s waiting for %s", time.monotonic() - watch.start_s, what)
            raise KeyboardInterrupt
        _check_children(launch)
        left = deadline - time.monotonic()
        if left <= 0:
            detail = f": {explain()}" if explain is not None else ""
            raise LaunchError(f"timed out after {timeout_s:.0f} s waiting for {what}{detail}{_paused_note(launch)}")
        if (waited := watch.check()) is not None:
            _report_launcher_stall(launch, watch, waited, explain)
        event = launch.bus.next_event(min(left, 0.2))
        if event is not None:
            on_event(event)


def launch_run(config: RunConfig, *, say: Callable[[str], None] | None = None) -> Path:
    """Run a whole scenario; returns the output folder (frames.jsonl, summary.json, ...). ``say``: told each
    stage (generating the default scenario, starting the processes), with a progress bar of the frames;
    None: quiet (no stages, no bar)."""
    from vogs_cp.broker.zenoh_config import free_port, loopback_endpoint

    progress = say is not None
    say = say or (lambda text: None)
    rerun_spec = parse_rerun_spec(resolve_rerun(config.rerun, config.out))
    resolved = resolve_run(config, say=say)
    for warning in resolved.warnings:
        log.warning("%s", warning)
    out = Path(config.out)
    run_id = f"r{uuid.uuid4().hex[:10]}"
    _prepare_out(out)
    port = free_port()
    endpoint = config.listen[0] if config.listen else loopback_endpoint(port)
    launch = Launch(config, resolved, out, run_id, endpoint, say=say)
    # the router's login and the signing keys are apart: --no-sign keeps the login, only --no-login drops it
    launch.secrets = RunSecrets.create(out, launch.run_id, resolved.cavs) if config.login else None
    if not config.login:
        log.warning("--no-login: the router admits any client that reaches %s; anyone on this machine can "
                    "publish into the run%s", endpoint,
                    "" if config.sign else ", and with --no-sign nothing checks who sent what")
    wall_start = time.time()
    previous = {sig: signal.getsignal(sig) for sig in STOP_SIGNALS}  # SIGHUP (a closed terminal) as SIGTERM

    def on_signal(signum, _frame):
        launch.stopping = True

    for sig in previous:
        signal.signal(sig, on_signal)
    service, failure = None, None
    try:
        service = start_rerun_service(rerun_spec, log_path=out / "logs" / "rerun.log")
        _run(launch, progress)
        if launch.stopping:
            raise KeyboardInterrupt
    except BaseException as exc:
        failure = exc
        raise
    finally:
        if launch.bus is not None:
            _end_run(launch, complete=failure is None)
            launch.bus.close()  # its token goes: what stops a process that missed the end
        _stop_all(launch)
        if launch.secrets is not None:
            launch.secrets.remove()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        try:
            if rerun_spec.mode != "none":
                finish_recording(rerun_spec.path if rerun_spec.mode == "save" else out / SCENE_FILE)
        finally:
            if service is not None and rerun_spec.mode == "serve":
                service.stop()
            _write_final_summary(launch, failure, wall_s=time.time() - wall_start)
    return out


def _dropped(launch: Launch) -> dict[str, dict[str, int]]:
    """process -> "<kind>/<reason>" -> messages it refused (from their Stats; the launcher's own too)."""
    if launch.heard is None:
        return {}
    dropped = dict(launch.heard.dropped)
    for name in launch.children:  # a process's counts as it ended, when it wrote them: cumulative, the last word
        final = read_final_counts(launch.out, name)
        if final is not None:
            dropped.pop(name, None)
            if final["dropped"]:
                dropped[name] = final["dropped"]
    own = Counter(launch.bus.dropped) if launch.bus is not None else Counter()  # its inbound queue's refusals
    if launch.heard.forged:
        own["stats/unverified"] += launch.heard.forged
    if own:
        dropped[protocol.LAUNCHER_ID] = dict(own)
    return dropped


def _write_final_summary(launch: Launch, failure: BaseException | None, *, wall_s: float) -> None:
    """summary.json on every exit path: what was done, and with ``complete`` false the reason it stopped."""
    if failure is None:
        reason = None
    elif isinstance(failure, KeyboardInterrupt):
        reason = "interrupted (Ctrl-C, SIGTERM or SIGHUP)"
    else:
        reason = str(failure).splitlines()[0] if str(failure) else type(failure).__name__
    try:
        summary = build_summary(launch.out, config=launch.config, resolved=launch.resolved, wall_s=wall_s,
                                frames_wall_s=launch.frames_wall_s if failure is None else None,
                                cpu_ms_per_frame=launch.cpu_ms_per_frame if failure is None else None,
                                run_id=launch.run_id, departed=launch.departed, reason=reason,
                                rejoined=launch.heard.rejoined if launch.heard is not None else None,
                                dropped=_dropped(launch))
        write_summary(launch.out, summary)
    except OutputError as exc:  # a full disk: one line, the rows written so far stay as they are
        if failure is None:
            raise
        log.error("%s (after the run stopped: %s)", exc, reason)
    except Exception:  # noqa: BLE001 - a broken summary must not hide why the run stopped
        if failure is None:
            raise
        log.exception("could not write %s after the run stopped", launch.out / "summary.json")


def _run(launch: Launch, progress: bool) -> None:
    _start_broker(launch)
    _start_agents(launch)  # each waits for the broker to listen before it connects
    _await_broker(launch)
    _write_run_json(launch)
    _drive(launch, progress)


def _start_broker(launch: Launch) -> None:
    config = launch.config
    argv = ["broker", "--run", launch.run_id, "--out", str(launch.out), "--listen", launch.endpoint,
            "--launcher-timeout", str(config.start_timeout_s), *broker_argv(config)]
    if launch.secrets is not None:
        argv += ["--zenoh-users", str(launch.secrets.zenoh_users)]
    launch.say(f"starting the broker (Zenoh router and channel model `{config.channel}`) on {launch.endpoint}")
    _start(launch, "broker", argv, critical=True)


def _start_agents(launch: Launch) -> None:
    config, resolved = launch.config, launch.resolved
    agent_config = replace(config, data=resolved.data_root, scenario=resolved.scenario, split=resolved.split,
                           frames=resolved.n_frames, listen=(), connect=(launch.endpoint,), host_prefix=(),
                           encoder=resolved.encoder, fusion=resolved.fusion, device=resolved.device,
                           checkpoint=resolved.checkpoint)
    base = config_to_argv(agent_config)
    launch.say(f"starting {len(resolved.cavs)} agents ({', '.join(resolved.cavs)}; ego {', '.join(resolved.egos)}; "
               f"encoder {resolved.encoder}, fusion {resolved.fusion}, device {resolved.device}): loading models and "
               "kernels, a few seconds (a first run compiles the kernels: 10-40 s)")
    for cav in resolved.cavs:
        argv = ["agent", "--cav", cav, "--run-id", launch.run_id, "--egos", ",".join(resolved.egos),
                "--peers", ",".join(resolved.cavs), "--recording-id", launch.run_id, *base]
        _start(launch, cav, argv, critical=cav in resolved.egos)
        if launch.secrets is not None and cav not in resolved.egos:
            registry = ["--registry", str(launch.secrets.registry)] if launch.config.sign else []
            launch.rejoin[cav] = shlex.join(["vogs-cp", *argv, *registry, "--secrets-file",
                                             str(launch.secrets.folder / f"{cav}.json"), "--rejoin"])


def _write_run_json(launch: Launch, t0_wall_ns: int | None = None) -> None:
    resolved = launch.resolved
    run_json = {
        "run_id": launch.run_id,
        "zenoh_endpoint": launch.endpoint,
        "egos": list(resolved.egos),
        "ego": resolved.egos[0],
        "agents": {name: c.proc.pid for name, c in launch.children.items() if name != "broker"},
        "broker_pid": launch.children["broker"].proc.pid,
        "data": resolved.data_root,
        "scenario": resolved.scenario,
        "split": resolved.split,
        "frames": resolved.n_frames,
        "clock": launch.config.clock,
        # the run's private folder (credentials per process; removed when the run ends): what a restarted
        # agent reads with --secrets-file, never copied into <out>
        "secrets_dir": None if launch.secrets is None else str(launch.secrets.folder),
        "registry": None if launch.secrets is None or not launch.config.sign else str(launch.secrets.registry),
        # sender -> the command that brings it back after it died (a shell line; real-time clock: once frame 0's
        # wall time is fixed, the command carries it)
        "rejoin": {cav: command + (f" --t0-wall-ns {t0_wall_ns}" if t0_wall_ns is not None else "")
                   for cav, command in launch.rejoin.items()},
        "t0_wall_ns": t0_wall_ns,  # real-time clock: frame 0's capture on the wall clock (None until all are ready)
    }
    (launch.out / RUN_MARKER).write_text(json.dumps(run_json, indent=2))


class _Progress:
    """What the launcher hears on the bus: which agents are alive, which egos finished which frame, and
    what each process counted as dropped (its latest Stats). With a verifier only signed Stats count."""

    def __init__(self, verifier: protocol.Verifier | None) -> None:
        self.verifier = verifier
        self.alive: set[str] = set()
        self.done: dict[int, set[str]] = {}
        self.dropped: dict[str, dict[str, int]] = {}  # process -> "<kind>/<reason>" -> count
        self.late_control: dict[str, dict[str, int]] = {}  # process -> "<kind>" -> the run's own, out of window
        self.forged = 0
        self.sent_through: dict[str, int] = {}  # agent -> the newest frame of its sender Stats
        self.closed_through: dict[str, int] = {}  # ego -> the newest frame of its ego Stats (it closes in order)
        self.rejoined: list[dict] = []  # {"agent", "frame"}: a restarted agent took the run up from that frame

    def on_event(self, event) -> None:
        if event.kind == "alive":
            agent = keys.parse("alive", event.key)["agent"]
            (self.alive.add if event.joined else self.alive.discard)(agent)
        elif event.kind == "stats":
            try:
                message = protocol.decode(event.payload, verifier=self.verifier)
            except protocol.ProtocolError:
                self.forged += 1
                return
            if not isinstance(message, protocol.Stats):
                return
            if message.role in ("ego", "sender"):  # the newest frame each agent has done in that role
                through = self.closed_through if message.role == "ego" else self.sent_through
                through[message.agent] = max(message.frame, through.get(message.agent, -1))
            if message.role == "ego":
                self.done.setdefault(message.frame, set()).add(message.agent)
            elif message.role == "rejoin":
                self.rejoined.append({"agent": message.agent, "frame": int(message.frame)})
                log.info("agent %s rejoined the run at frame %d", message.agent, message.frame)
            counts = {k.removeprefix("dropped/"): int(v) for k, v in message.counters.items() if k.startswith("dropped/")}
            if counts:
                self.dropped[message.agent] = counts
            late = {k.removeprefix(LATE_CONTROL + "/"): int(v) for k, v in message.counters.items()
                    if k.startswith(LATE_CONTROL + "/")}
            if late:
                self.late_control[message.agent] = late


def _drive(launch: Launch, progress: bool) -> None:
    """Wait for every agent, then tick the frames (virtual clock) and wait for the egos to close them."""
    from vogs_cp.broker.zenoh_config import make_config

    resolved = launch.resolved
    login = None if launch.secrets is None else launch.secrets.credentials[protocol.LAUNCHER_ID]
    launch.bus = Bus(make_config(mode="client", connect=[launch.endpoint], auth=login.zenoh_auth if login else None),
                     run=launch.run_id)
    mine = login if launch.config.sign else None  # its signing key: --no-sign leaves the login alone
    heard = launch.heard = _Progress(None if mine is None else
                                     protocol.Verifier(protocol.KeyRegistry.load(launch.secrets.registry)))
    launch.bus.subscribe("stats")
    launch.bus.watch_alive()
    launch.bus.declare_alive(protocol.LAUNCHER_ID)  # agents on other hosts, or rejoining, stop when it goes
    t_start = time.monotonic()
    # The broker's token comes once its subscribers are declared (its router listens before): a clock started
    # earlier loses the first beacons and Stats.
    _wait_for(launch, lambda: {*resolved.cavs, protocol.BROKER_ID} <= heard.alive,
              timeout_s=launch.config.start_timeout_s,
              what="the broker and every agent to report ready (--start-timeout)", on_event=heard.on_event,
              explain=lambda: _not_ready(launch, heard.alive))
    launch.say(f"every agent is ready ({time.monotonic() - t_start:.0f} s): running {resolved.n_frames} frames, "
               f"{launch.config.clock} clock")
    t_first_wall_ns = None
    if launch.config.clock == REALTIME:
        # Frame 0 is captured a grace after every agent said it is ready, never at a fixed offset from launch.
        t_first_wall_ns = time.time_ns() + int(launch.config.start_grace_s * 1e9)
        start = protocol.Stats(protocol.LAUNCHER_ID, 0, START_ROLE, {"t0_wall_ns": float(t_first_wall_ns)})
        launch.bus.put("stats", protocol.encode(start, signer=mine.signer if mine else None),
                       agent=protocol.LAUNCHER_ID)
        _write_run_json(launch, t0_wall_ns=int(float(t_first_wall_ns)))
    bar = _progress_bar(resolved.n_frames, progress)
    # Processes started here (a host prefix that runs elsewhere, ssh, would measure only its client).
    prefixes = launch.config.host_prefixes()
    pids = {name: child.proc.pid for name, child in launch.children.items()
            if list(prefixes.get(name, [])[:3]) in ([], ["ip", "netns", "exec"])}
    cpu = CpuMeter()
    cpu.start(pids)
    t_first = time.monotonic()
    if t_first_wall_ns is not None:  # the frames start at frame 0's capture
        t_first += max(0.0, (t_first_wall_ns - time.time_ns()) / 1e9)
    finished = 0  # frames every ego has closed

    def wait_done(frame: int) -> None:
        nonlocal finished
        _wait_for(launch, lambda: set(resolved.egos) <= heard.done.get(frame, set()), timeout_s=FRAME_TIMEOUT_S,
                  what=f"the ego(s) to finish frame {frame}", on_event=heard.on_event)
        heard.done.pop(frame, None)
        cpu.update(pids)
        finished += 1
        bar.update(1)

    for frame in range(resolved.n_frames):
        # Senders may run LOOKAHEAD frames ahead of the ego: they encode frame t + 1 while the ego
        # closes frame t. Each agent still handles its frames in order and a sender waits for the
        # ego's frame beacon (sent only after the ego closed the frame before), so the run stays
        # deterministic.
        if frame - LOOKAHEAD - 1 >= finished:
            wait_done(finished)
        if launch.config.clock == VIRTUAL:
            clock = protocol.Clock(frame, capture_time_ns(frame, launch.resolved.capture_ns))
            launch.bus.put("clock", protocol.encode(clock, signer=mine.signer if mine else None))
            ticked = protocol.Stats(protocol.LAUNCHER_ID, frame, TICKED_ROLE, {"t_wall_ns": float(time.time_ns())})
            launch.bus.put("stats", protocol.encode(ticked, signer=mine.signer if mine else None),
                           agent=protocol.LAUNCHER_ID)  # a rejoining agent's lower bound (lifeline.TICKED_ROLE)
    while finished < resolved.n_frames:
        wait_done(finished)
    bar.close()
    launch.frames_wall_s = time.monotonic() - t_first
    if heard.late_control:  # the run's own messages after their frame closed: neither forged nor dropped as such
        late = sum((Counter(d) for d in heard.late_control.values()), Counter())
        launch.say("late control messages (the run's own, after the receiver closed their frame): "
                   + ", ".join(f"{k} {v}" for k, v in sorted(late.items())))
    launch.cpu_ms_per_frame = cpu.per_frame_ms(resolved.n_frames)
    _wait_agents_exit(launch)
    _check_children(launch, final=True)


def _wait_agents_exit(launch: Launch, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    for name in launch.resolved.cavs:
        child = launch.children[name]
        if child.proc.poll() is None:
            try:
                child.proc.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                log.warning("agent %s did not exit after the last frame", name)


def _progress_bar(total: int, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc="frames", unit="frame", disable=not enabled, file=sys.stderr)
