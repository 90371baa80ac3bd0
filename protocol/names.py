"""The names the wire and the run settings share, in a module that imports nothing heavy (flags are checked
against them before torch loads)."""

from __future__ import annotations

CODECS = ("f32", "f16", "compact")  # payload codecs (protocol.codecs)
MAX_GAUSSIANS = 1 << 21  # bound on a packet's n before anything is allocated
MAX_MESSAGE_BYTES = 64 << 20  # bound on a whole message (protocol.envelope), so on what a frame's packet can need
# compact's precision presets (codec options): "coarse" spends 6 bits per rotation component and 9 per
# mean axis instead of 8 and the per-packet choice (13 on the learned encoder's Gaussians); under a
# byte budget the bytes it saves carry more Gaussians (docs/results/budget)
PRECISIONS = {"full": {}, "coarse": {"rotation_bits": 6, "mean_bits": 9}}
POLICIES = ("confidence", "random", "stratified", "lacks", "lacks-rare", "lacks-rare-size")  # budgeted selection (protocol.budget)
VIEW_POLICIES = ("lacks", "lacks-rare", "lacks-rare-size")  # those that need the receiver's cameras (protocol.visibility)
DEFAULT_POLICY = "lacks-rare-size"  # the runs' and sweeps' default: the most of the gain kept per byte (docs/results/budget)
VIRTUAL, REALTIME = "virtual", "realtime"
CLOCKS = (VIRTUAL, REALTIME)  # the run's clocks (docs/DESIGN.md, "Clocks")
# The identities of a run besides its agents: the launcher publishes the clock, the broker the flushes and
# its own stats. No agent may take these ids.
LAUNCHER_ID, BROKER_ID = "launcher", "broker"
RESERVED_IDS = (LAUNCHER_ID, BROKER_ID)
MAX_AGENTS = 7  # agents in one run at most (the launcher takes a scenario's first 7 CAVs; protocol.inbound's caps)
