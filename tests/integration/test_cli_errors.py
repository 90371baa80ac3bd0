"""A newcomer's mistakes, through the real command line: every failure says why in one line and exits
non-zero, settings are checked before anything heavy loads, and the run says what it clamps."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

pytestmark = pytest.mark.integration


def cli(*args: str, env: dict[str, str] | None = None, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-X", "importtime", "-m", "vogs_cp", *args], capture_output=True,
                          text=True, timeout=timeout, env={**os.environ, **(env or {})})


def error_lines(done: subprocess.CompletedProcess) -> list[str]:
    """stderr without -X importtime's lines."""
    return [line for line in done.stderr.splitlines() if line.strip() and not line.startswith("import time:")]


def imported(done: subprocess.CompletedProcess) -> set[str]:
    return {line.split("|")[-1].strip() for line in done.stderr.splitlines() if line.startswith("import time:")}


def test_no_command_is_an_error_with_the_usage():
    done = cli()
    assert done.returncode == 2
    assert "no command given" in done.stderr and "commands:" in done.stderr


@pytest.mark.parametrize(
    ("args", "message"),
    [(("--codec", "zip"), "--codec: 'zip' is not one of f32, f16, compact"),
     (("--channel", "wifi"), "--channel: 'wifi' is not one of ideal, dsrc, dsrc-27, cv2x"),
     (("--selection", "best", "--budget", "20KB"), "--selection: 'best' is not one of"),
     (("--gt", "lidar"), "--gt: 'lidar' is not one of surface, observed"),
     (("--device", "tpu"), "--device must be auto, cpu or cuda[:N]"),
     (("--pose-noise", "0.1:0.2:0.3"), "--pose-noise")],
)
def test_bad_settings_fail_at_once_in_one_line_before_torch_loads(args, message, tmp_path):
    done = cli("run", "--out", str(tmp_path / "out"), *args)
    assert done.returncode == 2
    assert error_lines(done) == [error_lines(done)[0]] and message in error_lines(done)[0]
    assert error_lines(done)[0].startswith("vogs-cp run: error:")
    assert "torch" not in imported(done) and "zenoh" not in imported(done)
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())


def test_abbreviated_flags_are_refused():
    done = cli("run", "--frame", "2")
    assert done.returncode == 2 and "unrecognized arguments: --frame" in done.stderr


def test_out_that_is_a_file_or_read_only_is_one_line(tmp_path):
    a_file = tmp_path / "file"
    a_file.write_text("x")
    done = cli("run", "--out", str(a_file))
    assert done.returncode == 2 and error_lines(done) == [f"vogs-cp run: error: --out: {a_file} is a file, not a folder"]
    if os.geteuid() == 0:
        return  # root writes anywhere: the read-only case cannot be made here
    locked = tmp_path / "locked"
    locked.mkdir(mode=0o500)
    done = cli("run", "--out", str(locked / "run"))
    assert done.returncode == 2 and len(error_lines(done)) == 1 and str(locked / "run") in error_lines(done)[0]


def test_clamped_frames_and_a_lone_cav_are_said(runner):
    result = runner.run("--frames", "1000", "--cavs", "1", name="lone")
    assert result.returncode == 0, result.report()
    assert "--frames 1000: scenario" in result.log and "has 20 frames; running all 20" in result.log
    assert "nobody to collaborate with" in result.log
    summary = result.summary()
    assert summary["frames"] == 20 and len(summary["warnings"]) == 2 and summary["complete"] is True


def test_an_agent_that_fails_fails_the_run_with_its_last_line(runner, cache_home, tmp_path):
    (tmp_path / "sitecustomize.py").write_text(textwrap.dedent("""
        import os, sys
        if "agent" in sys.argv and os.environ.get("VOGS_CP_TEST_FAILING_CAV") in sys.argv:
            sys.stderr.write("vogs-cp agent: error: simulated start-up failure\\n")
            sys.stderr.flush()
            os._exit(2)
    """))
    from vogs_cp.scenarios import default_scenario, open_dataset

    scenario = open_dataset(default_scenario(cache_dir=cache_home / "vogs-cp")).scenarios[0]
    sender = next(c for c in scenario.cav_ids if c != scenario.ego_id)  # the run's ego is the scenario's
    result = runner.run("--frames", "3", name="failing",
                        env={"PYTHONPATH": str(tmp_path), "VOGS_CP_TEST_FAILING_CAV": sender})
    assert result.returncode == 2
    assert f"agent {sender} failed with exit code 2: vogs-cp agent: error: simulated start-up failure" in result.log
    summary = result.summary()  # written all the same
    assert summary["complete"] is False and f"agent {sender} failed" in summary["reason"]
    # the broker heard the run's end (told again until it closed: it had not subscribed when it was first told)
    assert "the launcher ended the run" in (result.out / "logs" / "broker.log").read_text()
    assert "did not close its router" not in result.log


def test_strict_a_corrupt_frame_file_fails_the_run_in_one_line_and_loses_no_earlier_row(runner, cache_home, tmp_path):
    import shutil

    from vogs_cp.scenarios import default_scenario, open_dataset

    data = tmp_path / "data"
    shutil.copytree(default_scenario(cache_dir=cache_home / "vogs-cp"), data)
    scenario = open_dataset(data).scenarios[0]
    broken = scenario.cav_path(scenario.ego_id) / f"{scenario.timestamps[3]}.yaml"
    broken.write_text("lidar_pose: [1, 2\n")
    result = runner.run("--data", str(data), "--frames", "6", "--strict", name="corrupt")
    assert result.returncode == 2
    errors = [line for line in result.log.splitlines() if "error" in line.lower()]
    assert errors and str(broken) in errors[-1], result.log[-2000:]
    assert [r["frame"] for r in result.rows()] == [0, 1, 2]
    summary = result.summary()
    assert summary["complete"] is False and summary["rows"] == 3 and summary["miou"] is not None


def test_out_is_never_root_home_or_a_folder_of_the_users(tmp_path):
    home = tmp_path / "home"
    home.mkdir()
    for out, message in (("/", "--out: / is the root folder; give a folder of its own (e.g. runs/demo)"),
                         (str(home), f"--out: {home} is your home folder; give a folder of its own")):
        done = cli("run", "--out", out, env={"HOME": str(home)})
        assert done.returncode == 2 and len(error_lines(done)) == 1 and message in error_lines(done)[0], done.stderr
    mine = tmp_path / "notes"
    (mine / "logs").mkdir(parents=True)
    (mine / "logs" / "experiment-notes.txt").write_text("mine")
    done = cli("run", "--out", str(mine))
    assert done.returncode == 2 and error_lines(done) == [
        f"vogs-cp run: error: --out: {mine} is not empty and holds no previous run (run.json); give a new or empty "
        "folder, or --force to write into it (only the files a run writes are replaced)"]
    assert (mine / "logs" / "experiment-notes.txt").read_text() == "mine"


def test_a_recording_into_a_missing_folder_is_refused_before_anything_starts(tmp_path):
    target = tmp_path / "nonexistent" / "x.rrd"
    done = cli("run", "--out", str(tmp_path / "run"), "--rerun", f"save:{target}")
    assert done.returncode == 2 and error_lines(done) == [
        f"vogs-cp run: error: --rerun save:{target}: the folder {target.parent} does not exist (create it, or save "
        "elsewhere)"]
    assert not target.parent.exists() and not (tmp_path / "run" / "run.json").exists()


def test_force_keeps_what_the_run_did_not_write(runner, tmp_path):
    out = tmp_path / "force"  # the runner's --out for name="force"
    for name, text in (("keys/id_ed25519", "private"), ("logs/experiment-notes.txt", "notes"), ("egos/README", "x")):
        (out / name).parent.mkdir(parents=True, exist_ok=True)
        (out / name).write_text(text)
    refused = runner.run("--frames", "2", name="force")
    assert refused.returncode == 2 and "--force" in refused.log
    result = runner.run("--frames", "2", "--force", name="force")
    assert result.returncode == 0, result.report()
    assert (out / "keys" / "id_ed25519").read_text() == "private" and (out / "keys" / "registry.json").is_file()
    assert (out / "logs" / "experiment-notes.txt").read_text() == "notes" and (out / "egos" / "README").exists()
    again = runner.run("--frames", "2", name="force")  # now a previous run's folder: no --force needed
    assert again.returncode == 0, again.report()
    assert (out / "keys" / "id_ed25519").read_text() == "private"


def test_an_agent_stopped_while_it_waits_for_its_router_leaves_at_once(cache_home, tmp_path):
    """A run starts its agents with the broker: an agent waits for the router's port, and SIGTERM then
    (the run stopped before it began) ends it at once, not after its 120 s wait, with 128 + SIGTERM: a stop,
    which the launcher never takes for a normal end."""
    from vogs_cp.broker.zenoh_config import free_port, loopback_endpoint
    from vogs_cp.scenarios import default_scenario

    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1", XDG_CACHE_HOME=str(cache_home))
    argv = [sys.executable, "-m", "vogs_cp", "agent", "--cav", "493", "--run-id", "rwait", "--data",
            str(default_scenario()), "--encoder", "oracle", "--fusion", "zero-shot", "--out", str(tmp_path / "out"),
            "--connect", loopback_endpoint(free_port()), "--no-sign"]
    with open(tmp_path / "agent.log", "wb") as log:
        proc = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, env=env)
    try:
        deadline = time.monotonic() + 120
        while "waiting for the router" not in (tmp_path / "agent.log").read_text():
            assert proc.poll() is None and time.monotonic() < deadline, (tmp_path / "agent.log").read_text()
            time.sleep(0.1)
        time.sleep(0.5)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=5) == 128 + signal.SIGTERM, (tmp_path / "agent.log").read_text()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_the_end_of_a_run_says_what_it_ran_and_warns_when_nothing_was_fused(runner):
    result = runner.run("--frames", "2", "--channel", "dsrc", "--ego", "all", "--rerun", "save", name="dsrc",
                        quiet=False)
    assert result.returncode == 0, result.report()
    log = result.log
    assert "  settings              budget none, codec f32 (full), channel dsrc, clock virtual" in log
    warned = [line for line in log.splitlines() if line.startswith("  warning               ")]
    assert any(("every packet was late" in w or "no packet was fused (late" in w) and "try --codec compact" in w
               for w in warned), warned
    summary = result.summary()
    assert any(w.startswith(("every packet was late", "no packet was fused")) for w in summary["warnings"])
    assert "per ego                single IoU / mIoU" in log
    for ego in summary["resolved"]["egos"]:
        assert any(line.startswith(f"  {ego} ") for line in log.splitlines()), ego
    assert f"  recording             {result.out / 'scene.rrd'}" in log
    code = summary["versions"]["code"]
    assert len(code.removesuffix("-dirty")) == 40 or code == summary["versions"]["vogs_cp"]
    assert summary["resolved"]["data"] and "checkpoint_sha256" in summary["resolved"]
