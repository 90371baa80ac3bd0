"""How an ego splits its per-frame byte budget (the paper's beta) among its neighbours.

The ego cannot know what a neighbour will have in its ROI this frame, but it knows what each one
sent last frame and what it had granted: a neighbour that sent less than it was granted (by more
than one Gaussian's size) was not cut by the budget, so what it sent is its demand. Those get
their demand times a margin; the rest of the budget is split equally among the neighbours that
filled their allowance (or that it knows nothing of). The first frame is an equal split. The sum
of the grants never exceeds the budget.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

SLACK_BYTES = 96  # one f32 Gaussian: a packet within this of its allowance was cut by it


def split_budget(
    budget: int,
    peers: Sequence[str],
    last: Mapping[str, tuple[int, int]],  # peer -> (bytes it sent last frame, bytes it was granted)
    *,
    margin: float = 1.25,
) -> dict[str, int]:
    peers = sorted(set(peers))
    if not peers:
        return {}
    satisfied = {}
    for peer in peers:
        if peer in last:
            sent, granted = last[peer]
            if sent < granted - SLACK_BYTES:
                satisfied[peer] = int(sent * margin) + SLACK_BYTES
    hungry = [p for p in peers if p not in satisfied]
    total_satisfied = sum(satisfied.values())
    if total_satisfied > budget or not hungry:
        # Everyone fits, or the demands alone exceed the budget: scale the demands to the budget,
        # and hand any remainder to the hungry ones.
        scale = min(1.0, budget / total_satisfied) if total_satisfied else 1.0
        grants = {p: int(d * scale) for p, d in satisfied.items()}
        spare = budget - sum(grants.values())
        for p in hungry:
            grants[p] = spare // len(hungry)
        if not hungry and spare > 0:
            for p in peers:
                grants[p] += spare // len(peers)
        return grants
    share = (budget - total_satisfied) // len(hungry)
    return {**satisfied, **{p: share for p in hungry}}


@dataclass
class AllowanceBook:
    """An ego's allowances: what it granted in its latest beacon, and what each sender used of its grant
    in the last closed frame (``split_budget``'s ``last``)."""

    budget: int | None  # bytes per frame; None: no budget, no allowances
    granted: dict[str, int] = field(default_factory=dict)
    last_use: dict[str, tuple[int, int]] = field(default_factory=dict)  # sender -> (bytes sent, bytes granted)

    def grant(self, peers: Sequence[str]) -> dict[str, int]:
        """The allowances of the next beacon, to the peers still in the run."""
        self.granted = split_budget(self.budget, peers, self.last_use) if self.budget is not None and peers else {}
        return self.granted

    def book_delivered(self, delivered: Mapping[str, int]) -> None:
        """sender -> bytes of its packet that the broker delivered and that arrived (fused, late or rejected
        alike: known before decoding)."""
        self.last_use = {s: (n, self.granted[s]) for s, n in delivered.items() if s in self.granted}
