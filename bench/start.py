"""The start of a run: agents forked from the launcher's fork server against agents started each as its own
`vogs-cp agent` process (``VOGS_CP_FORK=0``). Prints JSON lines.

    .venv/bin/python bench/start.py [--runs 3] [--frames 1] [--encoder oracle --fusion zero-shot]

Runs `vogs-cp run` as a user does (a subprocess, `--rerun none --quiet`, the default scenario), alternating
the two ways, ``--runs`` times each. One line per run (``start_run``: its wall time to the launcher's exit,
``frames_wall_s`` from its summary), then ``start_median`` per way and ``start_ratio`` (forked / spawned, of
the medians, measured in this process's runs). Without ``--encoder`` and ``--fusion`` the run's defaults
(the learned encoder and fusion) run.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from vogs_cp.agents.launch.forked import FORK_ENV
from vogs_cp.agents.records import SUMMARY_FILE

WAYS = {"forked": "1", "spawned": "0"}


def one_run(way: str, args: argparse.Namespace, folder: Path) -> dict:
    out = folder / f"{way}-{time.monotonic_ns()}"
    models = [f for flag, value in (("--encoder", args.encoder), ("--fusion", args.fusion)) if value
              for f in (flag, value)]
    argv = [sys.executable, "-m", "vogs_cp", "run", "--out", str(out), "--frames", str(args.frames), "--rerun",
            "none", "--quiet", *models]
    env = dict(os.environ, OMP_NUM_THREADS="1", **{FORK_ENV: WAYS[way]})
    t0 = time.monotonic()
    proc = subprocess.run(argv, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    wall = time.monotonic() - t0
    if proc.returncode != 0:
        raise SystemExit(f"bench/start.py: `vogs-cp run` ({way}) failed with {proc.returncode}: {proc.stderr[-2000:]}")
    summary = json.loads((out / SUMMARY_FILE).read_text())
    return {"metric": "start_run", "way": way, "wall_s": round(wall, 3), "frames_wall_s": summary["frames_wall_s"],
            "frames": summary["frames"], "encoder": summary["resolved"]["encoder"],
            "fusion": summary["resolved"]["fusion"], "miou": summary["miou"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=3, help="runs of each way (default 3)")
    parser.add_argument("--frames", type=int, default=1, help="frames of each run (default 1)")
    parser.add_argument("--encoder", default=None, help="the run's --encoder (default: the run's own default)")
    parser.add_argument("--fusion", default=None, help="the run's --fusion (default: the run's own default)")
    args = parser.parse_args()
    rows: dict[str, list[dict]] = {way: [] for way in WAYS}
    with tempfile.TemporaryDirectory(prefix="vogs-cp-bench-start-") as tmp:
        one_run("forked", args, Path(tmp))  # a first run generates the default scenario and loads the caches
        for _ in range(args.runs):
            for way in WAYS:
                row = one_run(way, args, Path(tmp))
                rows[way].append(row)
                print(json.dumps(row), flush=True)
    medians = {}
    for way, runs in rows.items():
        medians[way] = statistics.median(r["wall_s"] for r in runs)
        print(json.dumps({"metric": "start_median", "way": way, "runs": len(runs), "frames": args.frames,
                          "wall_s": medians[way],
                          "frames_wall_s": statistics.median(r["frames_wall_s"] for r in runs),
                          "encoder": runs[0]["encoder"], "fusion": runs[0]["fusion"]}), flush=True)
    print(json.dumps({"metric": "start_ratio", "forked_over_spawned": round(medians["forked"] / medians["spawned"], 3),
                      "cpu": os.cpu_count()}), flush=True)


if __name__ == "__main__":
    main()
