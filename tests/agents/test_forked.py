"""A local agent forked from the launcher's fork server (agents/launch/forked.py) is the process
``children.spawn`` would start: its own session, its log, the environment and descriptors it was given,
its command line's site hooks, its exit code or signal, and it dies with the server's launcher."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest
from proc_helpers import pid_alive

from vogs_cp.agents.launch.forked import spawn_forked, stop_server

REPORT_ENV = "VOGS_CP_TEST_FORK_REPORT"


@pytest.fixture(autouse=True, scope="module")
def _server_stops():
    """The fork server these tests start in the pytest process ends with them, not with the session."""
    yield
    stop_server()


def report_hook(folder) -> dict[str, str]:
    """A sitecustomize.py that, in an `agent` child, writes what the child sees into $VOGS_CP_TEST_FORK_REPORT,
    then waits for SIGTERM (with --wait) or exits with code 7."""
    folder.mkdir()
    (folder / "sitecustomize.py").write_text(textwrap.dedent(f"""
        import json, os, signal, sys
        if "agent" in sys.argv and "{REPORT_ENV}" in os.environ:
            fd = int(sys.argv[sys.argv.index("--secrets-fd") + 1])
            report = {{"argv": sys.argv, "pid": os.getpid(), "sid": os.getsid(0), "secret": os.read(fd, 100).decode(),
                       "omp": os.environ.get("OMP_NUM_THREADS"), "mine": os.environ.get("VOGS_CP_TEST_MINE"),
                       "comm": open("/proc/self/comm").read().strip()}}
            print("the hook ran", flush=True)
            with open(os.environ["{REPORT_ENV}"] + ".part", "w") as f:
                json.dump(report, f)
            os.replace(os.environ["{REPORT_ENV}"] + ".part", os.environ["{REPORT_ENV}"])
            if "--wait" in sys.argv:
                signal.pause()
            os._exit(7)
    """))
    return {"PYTHONPATH": str(folder)}


def _start(tmp_path, *extra: str):
    env = {k: v for k, v in os.environ.items() if k != "OMP_NUM_THREADS"}
    env.update(report_hook(tmp_path / "hook"), VOGS_CP_TEST_MINE="yes", **{REPORT_ENV: str(tmp_path / "report.json")})
    r, w = os.pipe()
    os.write(w, b"the credentials")
    os.close(w)
    try:
        proc = spawn_forked(["agent", "--cav", "941", "--secrets-fd", str(r), *extra], log_path=tmp_path / "941.log",
                            env=env, pass_fds=[r])
    finally:
        os.close(r)
    return proc


def _report(tmp_path, proc) -> dict:
    path = tmp_path / "report.json"
    deadline = time.monotonic() + 120
    while not path.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    assert path.exists(), (tmp_path / "941.log").read_text()
    return json.loads(path.read_text())


def test_a_forked_agent_has_its_session_log_environment_descriptor_and_exit_code(tmp_path):
    proc = _start(tmp_path)
    assert proc.wait(timeout=120) == 7 and proc.returncode == 7 and proc.poll() == 7
    report = _report(tmp_path, proc)
    assert report["pid"] == proc.pid and report["sid"] == proc.pid  # its own session, as start_new_session
    assert report["argv"][1:4] == ["agent", "--cav", "941"]
    assert report["secret"] == "the credentials"  # --secrets-fd names the descriptor as the child holds it
    assert report["mine"] == "yes" and report["omp"] == "1"  # its environment, one math thread by default
    assert report["comm"] == "vogs-cp 941"
    assert "the hook ran" in (tmp_path / "941.log").read_text()


def test_a_forked_agent_stopped_by_a_signal_reads_as_killed_by_it(tmp_path):
    proc = _start(tmp_path, "--wait")
    _report(tmp_path, proc)
    try:
        proc.wait(timeout=0.2)
        raise AssertionError("it should still be waiting")
    except subprocess.TimeoutExpired:
        pass
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=60) == -signal.SIGTERM


def test_forked_agents_die_with_their_launcher_and_so_does_the_server(tmp_path):
    """A launcher killed by SIGKILL: its fork server ends (only the launcher holds its pipe), and the agent,
    the server's child, gets SIGTERM from the kernel (PDEATHSIG)."""
    script = tmp_path / "launcher.py"
    script.write_text(textwrap.dedent(f"""
        import os, signal, sys, time
        sys.path[:0] = [{str(os.path.dirname(__file__))!r}, {str(os.path.dirname(os.path.dirname(__file__)))!r}]
        import test_forked
        from pathlib import Path
        if __name__ == "__main__":  # multiprocessing's rule: a forked child imports the main module
            proc = test_forked._start(Path({str(tmp_path)!r}), "--wait")
            test_forked._report(Path({str(tmp_path)!r}), proc)
            print(proc.pid, flush=True)
            time.sleep(600)
    """))
    launcher = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    try:
        child = int(launcher.stdout.readline())
        server = int(open(f"/proc/{child}/stat").read().rsplit(")", 1)[1].split()[1])  # its parent
        assert server != launcher.pid and pid_alive(server)
        launcher.kill()
        launcher.wait(timeout=30)
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and (pid_alive(child) or pid_alive(server)):
            time.sleep(0.05)
        assert not pid_alive(child) and not pid_alive(server)
    finally:
        if launcher.poll() is None:
            launcher.kill()
            launcher.wait()


def test_the_servers_imports_start_no_thread_and_no_rerun():
    """What the fork server imports (``PRELOAD``) leaves it one thread, so a fork copies a whole process; rerun,
    which starts 3 threads at import, is not among what an agent imports before a recording asks for it."""
    code = ("import os, sys\n"
            "from vogs_cp.agents.launch.forked import PRELOAD\n"
            "for name in PRELOAD: __import__(name)\n"
            "print(len(os.listdir('/proc/self/task')), 'rerun' in sys.modules)")
    env = {k: v for k, v in os.environ.items() if k != "OMP_NUM_THREADS"}
    from vogs_cp.agents.launch.children import child_env

    out = subprocess.run([sys.executable, "-c", code], env=child_env(env), capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["1", "False"]
