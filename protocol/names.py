"""The names the wire and the run settings share, in a module that imports nothing heavy (flags are checked
against them before torch loads)."""

from __future__ import annotations

CODECS = ("f32", "f16", "compact")  # payload codecs (protocol.codecs)
POLICIES = ("confidence", "random", "stratified")  # budgeted selection policies (protocol.budget)
VIRTUAL, REALTIME = "virtual", "realtime"
CLOCKS = (VIRTUAL, REALTIME)  # the run's clocks (docs/DESIGN.md, "Clocks")
