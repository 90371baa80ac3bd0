"""Soak: a long run of many CAVs, and whether any process grows. Prints JSON lines.

    .venv/bin/python bench/soak.py [--cavs 7] [--frames 500] [--quick]

Generates (once, cached beside the default scenario) a town of ``--cavs`` CAVs and ``--frames`` frames,
runs `vogs-cp run` over it (virtual clock, every CAV an agent, the oracle encoder unless ``--encoder`` says
otherwise, no recording), and samples each process's resident memory (/proc/<pid>/status VmRSS) while it
runs. ``soak_rss_growth`` per process compares its resident memory once warm (after ``--warm`` frames) with
its last sample before the end; the goal is under 10 %. ``soak_frames_per_s`` is the run's frames per
wall second (its summary's real-time factor times 10).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from vogs_cp.agents.config import RUN_MARKER
from vogs_cp.agents.records import FRAMES_FILE, SUMMARY_FILE


def rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


def soak_town(cavs: int, frames: int, *, seed: int) -> Path:
    from vogs_cp.scenarios import cache_root, generate_town

    root = cache_root() / f"soak-{cavs}cav-{frames}f-seed{seed}"
    if not (root / ".complete").exists():
        tic = time.monotonic()
        generate_town(root, seed=seed, n_cavs=cavs, n_frames=frames, splits={"test": 1}, progress=True)
        (root / ".complete").write_text("")
        print(json.dumps({"metric": "soak_generate_s", "value": round(time.monotonic() - tic, 1), "unit": "s",
                          "cavs": cavs, "frames": frames, "cores": os.cpu_count()}), flush=True)
    return root


def sample(out: Path, proc: subprocess.Popen, warm: int) -> tuple[dict[str, float], dict[str, float], dict]:
    """Follow the run: resident memory per process once ``warm`` frames are done, and the last sample."""
    warm_rss: dict[str, float] = {}
    last_rss: dict[str, float] = {}
    run: dict = {}
    while proc.poll() is None:
        time.sleep(0.5)
        if not run and (out / RUN_MARKER).exists():
            run = json.loads((out / RUN_MARKER).read_text())
        if not run:
            continue
        pids = {"broker": run["broker_pid"], **run["agents"]}
        rows = len((out / FRAMES_FILE).read_text().splitlines()) if (out / FRAMES_FILE).exists() else 0
        for name, pid in pids.items():
            mb = rss_mb(pid)
            if mb is None:
                continue
            if rows >= warm and name not in warm_rss:
                warm_rss[name] = mb
            last_rss[name] = mb
    return warm_rss, last_rss, run


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cavs", type=int, default=7)
    parser.add_argument("--frames", type=int, default=500)
    parser.add_argument("--warm", type=int, default=30, help="frames after which a process counts as warm")
    parser.add_argument("--encoder", default="oracle")
    parser.add_argument("--seed", type=int, default=101)
    parser.add_argument("--quick", action="store_true", help="7 CAVs, 60 frames")
    args = parser.parse_args()
    if args.quick:
        args.frames, args.warm = 60, 15
    data = soak_town(args.cavs, args.frames, seed=args.seed)
    with tempfile.TemporaryDirectory(prefix="vogs-soak-") as tmp:
        out = Path(tmp) / "run"
        argv = [sys.executable, "-m", "vogs_cp", "run", "--data", str(data), "--out", str(out), "--quiet",
                "--rerun", "none", "--encoder", args.encoder, "--fusion", "zero-shot" if args.encoder == "oracle"
                else "auto"]
        with open(Path(tmp) / "run.log", "wb") as log:
            proc = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT,
                                    env={**os.environ, "OMP_NUM_THREADS": "1"})
        warm, last, run = sample(out, proc, args.warm)
        if proc.returncode != 0:
            print((Path(tmp) / "run.log").read_text()[-3000:], file=sys.stderr)
            return 1
        summary = json.loads((out / SUMMARY_FILE).read_text())
    context = {"cavs": len(summary["resolved"]["cavs"]), "frames": summary["frames"], "encoder": summary["encoder"],
               "fusion": summary["fusion"], "clock": "virtual", "cores": os.cpu_count()}
    for name in sorted(warm):
        growth = (last[name] - warm[name]) / warm[name]
        print(json.dumps({"metric": "soak_rss_growth", "value": round(100 * growth, 2), "unit": "%",
                          "process": name, "warm_mb": round(warm[name], 1), "last_mb": round(last[name], 1),
                          "warm_after_frames": args.warm, "goal": 10.0, **context}), flush=True)
    print(json.dumps({"metric": "soak_frames_per_s", "value": round(summary["realtime_factor"] * 10, 3),
                      "unit": "frame/s", "dropped": summary["dropped_by_reason"], **context}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
