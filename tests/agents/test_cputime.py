"""The launcher's CPU meter: per-process CPU per frame from /proc (Linux); the summary's lines that read
it (the machine's budget, and what to try when the cores fell behind the wall clock)."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from vogs_cp.agents.launch.cputime import CpuMeter, process_cpu_s

pytestmark = pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs /proc (Linux)")


def _spin(seconds: float) -> None:
    end = time.process_time() + seconds
    while time.process_time() < end:
        pass


def test_a_process_cpu_time_grows_with_its_work() -> None:
    before = process_cpu_s(os.getpid())
    _spin(0.3)
    after = process_cpu_s(os.getpid())
    assert before is not None and after is not None
    assert 0.2 <= after - before <= 2.0


def test_the_meter_divides_by_frames_and_keeps_a_gone_process_last_reading() -> None:
    child = subprocess.Popen([sys.executable, "-c", "import time\nend = time.process_time() + 0.4\n"
                              "while time.process_time() < end: pass\ntime.sleep(30)"])
    try:
        pids = {"me": os.getpid(), "child": child.pid}
        meter = CpuMeter()
        meter.start(pids)
        _spin(0.3)
        deadline = time.monotonic() + 20
        while (process_cpu_s(child.pid) or 0.0) < 0.35 and time.monotonic() < deadline:
            time.sleep(0.05)
        meter.update(pids)
    finally:
        child.kill()
        child.wait()
    meter.update(pids)  # the child is gone: its last reading stays
    per_frame = meter.per_frame_ms(2)
    assert set(per_frame) == {"me", "child"}
    assert 100 <= per_frame["me"] <= 1000  # 0.3 s of CPU over 2 frames
    assert 100 <= per_frame["child"] <= 1000
    assert process_cpu_s(child.pid) is None


def test_nothing_measured_gives_none() -> None:
    meter = CpuMeter()
    meter.start({"gone": 2**22 + 12345})  # no such process
    assert meter.per_frame_ms(10) is None


def test_machine_names_the_cpu_its_vector_extension_and_cores(tmp_path, monkeypatch) -> None:
    from vogs_cp.agents.launch import cputime

    here = cputime.machine()
    assert here["cores"] >= 1 and here["cpu"]
    if Path("/proc/cpuinfo").exists():
        assert here["cpu"] != "unknown"
    # the widest extension the flags list wins; no flags line: unknown (None), never a guess
    cpuinfo = tmp_path / "cpuinfo"
    cpuinfo.write_text("processor\t: 0\nmodel name\t: Test CPU 9000\nflags\t\t: fpu sse4_2 avx avx2 avx512f\n\n"
                       "processor\t: 1\nmodel name\t: Test CPU 9000\nflags\t\t: fpu sse4_2 avx avx2 avx512f\n")
    real_open = open
    monkeypatch.setattr("builtins.open", lambda path, *a, **k: real_open(cpuinfo if path == "/proc/cpuinfo" else path, *a, **k))
    assert cputime.machine()["cpu"] == "Test CPU 9000" and cputime.machine()["vector"] == "AVX-512"
    cpuinfo.write_text("model name\t: Old CPU\nflags\t\t: fpu sse4_2 avx avx2\n")
    assert cputime.machine()["vector"] == "AVX2"
    cpuinfo.write_text("model name\t: Odd CPU\n")
    assert cputime.machine() == {"cpu": "Odd CPU", "vector": None, "cores": here["cores"]}


def test_the_cpu_line_names_the_machine_and_its_budget() -> None:
    from vogs_cp.agents.launch.summary import _cpu_budget

    epyc = {"cpu": "AMD EPYC", "vector": "AVX2", "cores": 2}
    assert _cpu_budget(epyc) == "2 cores of AMD EPYC (AVX2) give 2 x 100 ms per frame"
    assert _cpu_budget({**epyc, "vector": None, "cores": 4}) == "4 cores of AMD EPYC give 4 x 100 ms per frame"
    cores = os.cpu_count() or 1
    assert _cpu_budget(None) == f"{cores} cores here give {cores} x 100 ms per frame"  # an older summary


def test_a_run_behind_the_wall_clock_is_told_what_to_try() -> None:
    from types import SimpleNamespace

    from vogs_cp.agents.launch.summary import _behind_hint

    shipped = SimpleNamespace(encoder="learned", resolved={"checkpoint": "/site/vogs_cp/agents/weights/vogs_cp.pt"})
    fast = SimpleNamespace(encoder="learned", resolved={"checkpoint": "/site/vogs_cp/agents/weights/vogs_cp_fast.pt"})
    oracle = SimpleNamespace(encoder="oracle", resolved={"checkpoint": None})
    assert _behind_hint(shipped).startswith("the cores did not keep up: try --ckpt fast (half the Gaussians")
    for summary in (fast, oracle):  # nothing lighter to offer: the clock and the hosts
        assert _behind_hint(summary) == "the cores did not keep up: try a lower --speed or more hosts (--host-prefix)"
