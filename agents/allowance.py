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
