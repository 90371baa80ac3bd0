"""The names the wire and the run settings share, in a module that imports nothing heavy (flags are checked
against them before torch loads)."""

from __future__ import annotations

CODECS = ("f32", "f16", "compact")  # payload codecs (protocol.codecs)
POLICIES = ("confidence", "random", "stratified", "lacks")  # budgeted selection policies (protocol.budget)
VIRTUAL, REALTIME = "virtual", "realtime"
CLOCKS = (VIRTUAL, REALTIME)  # the run's clocks (docs/DESIGN.md, "Clocks")
# The identities of a run besides its agents: the launcher publishes the clock, the broker the flushes and
# its own stats. No agent may take these ids.
LAUNCHER_ID, BROKER_ID = "launcher", "broker"
RESERVED_IDS = (LAUNCHER_ID, BROKER_ID)
