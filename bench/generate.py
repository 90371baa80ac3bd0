"""Benchmark: generate the default demo scenario (3 CAVs, 20 frames) and measure its occlusion gain.

Prints JSON lines: `generate_default_s` (wall time of `generate_town` with the default settings),
`generate_default_cpu_s` (CPU time of this process and its workers), and `collab_to_ego_occupied`
(collaborative / ego occupied voxels over all frames, with the minimum per frame).

    .venv/bin/python bench/generate.py [--workers N] [--keep DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import tempfile
import time
from pathlib import Path

from vogs_cp.scenarios import collaborative_gt, ego_gt, generate_town, open_dataset
from vogs_cp.scenarios.default import DEFAULT_CAVS, DEFAULT_FRAMES, DEFAULT_SEED
from vogs_cp.scenarios.generate import DEFAULT_IMAGE_SIZE, default_workers


def _cpu_s() -> float:
    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def main(workers: int | None, keep: Path | None) -> None:
    workers = default_workers() if workers is None else workers
    context = {"n_cavs": DEFAULT_CAVS, "n_frames": DEFAULT_FRAMES, "seed": DEFAULT_SEED,
               "image_size": f"{DEFAULT_IMAGE_SIZE[0]}x{DEFAULT_IMAGE_SIZE[1]}", "workers": workers,
               "cores": os.cpu_count(), "load_avg_1m": round(os.getloadavg()[0], 2)}
    with tempfile.TemporaryDirectory() as tmp:
        out = keep or Path(tmp)
        cpu0, t0 = _cpu_s(), time.perf_counter()
        generate_town(out, seed=DEFAULT_SEED, n_cavs=DEFAULT_CAVS, n_frames=DEFAULT_FRAMES, splits={"test": 1},
                      image_size=DEFAULT_IMAGE_SIZE, progress=False, workers=workers)
        wall, cpu = time.perf_counter() - t0, _cpu_s() - cpu0
        print(json.dumps({"metric": "generate_default_s", "value": round(wall, 2), "unit": "s", **context}))
        print(json.dumps({"metric": "generate_default_cpu_s", "value": round(cpu, 2), "unit": "s", **context}))
        s = open_dataset(out).scenarios[0]
        ratios, occ_e, occ_c = [], 0, 0
        for ts in s.timestamps:
            e = int((ego_gt(s, s.ego_id, ts) != 13).sum())
            c = int((collaborative_gt(s, s.ego_id, ts) != 13).sum())
            occ_e, occ_c = occ_e + e, occ_c + c
            ratios.append(c / e)
        print(json.dumps({"metric": "collab_to_ego_occupied", "value": round(occ_c / occ_e, 3), "unit": "ratio",
                          "min_per_frame": round(min(ratios), 3), "n": len(ratios), "seed": DEFAULT_SEED}))


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workers", type=int, default=None)
    parser.add_argument("--keep", type=Path, default=None, help="write the scenario here instead of a temp dir")
    args = parser.parse_args()
    main(args.workers, args.keep)
