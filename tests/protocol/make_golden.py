"""Write the golden packet files of tests/protocol/golden/ (run once; commit the bytes).

    .venv/bin/python tests/protocol/make_golden.py

A change of the wire format then shows as a failing test_golden.py: bump SCHEMA_VERSION (or, for a
change of the compact payload only, compact.LAYOUT) and regenerate on purpose, never silently.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from vogs_cp.protocol import Clock, Flush, GaussianPacket, LinkOutcome, PoseBeacon, Signer, Stats, encode
from vogs_cp_core import Gaussians

GOLDEN = Path(__file__).with_name("golden")
PRIVATE_KEY = bytes(range(32))  # a fixed test key: Ed25519 signatures are deterministic
POSE = np.array([[0.0, -1.0, 0.0, 10.0], [1.0, 0.0, 0.0, -5.0], [0.0, 0.0, 1.0, 1.5], [0.0, 0.0, 0.0, 1.0]])


def gaussians() -> Gaussians:
    """Three hand-written Gaussians with values exact in float16."""
    means = torch.tensor([[0.0, 0.0, 0.0], [-19.5, 18.25, -2.25], [12.0, -3.5, 0.75]])
    scales = torch.tensor([[0.5, 0.25, 1.0], [0.0625, 1.75, 0.125], [1.0, 1.0, 1.0]])
    rotations = torch.tensor([[1.0, 0.0, 0.0, 0.0], [0.5, 0.5, 0.5, 0.5], [0.0, 0.0, 0.0, 1.0]])
    opacities = torch.tensor([1.0, 0.5, 0.25])
    semantics = torch.zeros(3, 13)
    semantics[0, 4], semantics[1, 7], semantics[1, 0], semantics[2, 11] = 1.0, 0.75, 0.25, 0.5
    return Gaussians(means, scales, rotations, opacities, semantics)


def messages() -> dict[str, tuple[object, dict]]:
    """name -> (message, encode options)."""
    packet = GaussianPacket(
        "641", "650", 12, 34, 1_200_000_000, POSE, (-20, -20, -2.3), (20, 20, 0.9), gaussians()
    )
    signer = Signer("641", PRIVATE_KEY)
    return {
        "clock": (Clock(12, 1_200_000_000), {}),
        "beacon": (PoseBeacon("641", 12, 1_200_000_000, POSE, (-20, -20, -2.3), (20, 20, 0.9), {"650": 90_000}), {"signer": signer}),
        "packet_f32": (packet, {"codec": "f32", "signer": signer}),
        "packet_f16": (packet, {"codec": "f16"}),
        "packet_compact": (packet, {"codec": "compact", "entropy": False, "top_k": 2}),
        "packet_compact_coded": (packet, {"codec": "compact", "signer": signer}),
        "flush": (Flush("650", 12, 1_250_000_000, (LinkOutcome("641", 34, 500, "delivered", "", 4.25), LinkOutcome("-1", 2, 700, "lost", "loss", None))), {}),
        "stats": (Stats("641", 12, "sender", {"packets": 2.0, "bytes": 1200.0}), {}),
    }  # fmt: skip


def main() -> None:
    GOLDEN.mkdir(exist_ok=True)
    for name, (message, options) in messages().items():
        (GOLDEN / f"{name}.bin").write_bytes(encode(message, **options))


if __name__ == "__main__":
    main()
