"""Cross-agent Gaussian fusion (paper, section "Cross-Agent Gaussian Fusion") and the evaluated variants.

Every ego Gaussian k gathers the received Gaussians within rho (at most 32, nearest first). For each pair
an MLP reads z_kj = [f_ego_k | f_rel_kj] and proposes an update u_kj = (dm, s*, r*, a*, c*); the proposals
are pooled over the neighbours (mean or attention), then

    m^ = m + mean(dm),  s^ = s*,  r^ = r*,  a^ = a*,  c^ = alpha c + (1 - alpha) c*,
    alpha = conf(c) / (conf(c) + conf(c*)),  conf(v) = max(v / (1^T v + eps)).

Only ego Gaussians with at least one neighbour change. The proposal heads start at zero and are residual:
geometry and opacity around the ego Gaussian, the class semantics c* around the neighbour's own
(``semantic_proposal="neighbour"``), so an untrained module keeps the ego's geometry and blends the ego's
and its neighbours' semantics by confidence. (``"uniform"``, the first version, proposed
SEMANTIC_SCALE softplus(dc), which starts uniform and dilutes a confident ego Gaussian.)

Received Gaussians with no ego Gaussian within rho carry information the ego has not seen at all (the
occluded regions that make collaboration worth it); they are kept, as in stacking. The paper leaves them
out of its update rules; here (``refine_unmatched=True``, an extension) a per-Gaussian head reads their
own f_ego features and corrects their opacity and class semantics, residual and zero-initialised, so an
untrained module appends them unchanged; geometry stays as sent. Received Gaussians that do have an ego
partner are absorbed into it (``absorb_matched=True``, the default); with ``absorb_matched=False`` (an
extension) they are kept as well, and a head of their own, residual and zero-initialised like the unmatched
one, corrects their opacity and class semantics: the fused set then covers every voxel the stacking covers,
and the module learns where a received Gaussian repeats what the ego has. ``keep_unmatched=False`` returns
the refined ego set alone, as the paper's figure describes.

Which Gaussians change depends on the means alone: ``plan`` computes it once, and a frozen encoder's
plan can be reused over training steps (``fuse(..., plan=...)``, ``refine_parts``). The plan's neighbour
search runs compiled on the CPU (``neighbors``, backend "auto": the torch search's result to the bit,
two thirds of the eager forward); ``backend="torch"`` keeps the reference search. Everything after
the plan is torch, differentiable.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import torch
from torch import Tensor, nn

from vogs_cp_core.encoder import SEMANTIC_SCALE, refine_semantics
from vogs_cp_core.gaussians import NUM_CLASSES, SCALE_MAX, SCALE_MIN, Gaussians
from vogs_cp_core.neighbors import Backend, Neighbourhood, radius_neighbors_and_hits
from vogs_cp_core.rotations import quat_canonical, quat_normalize

FUSION_VARIANTS = ("single", "zero-shot", "naive", "learned")
SEMANTIC_PROPOSALS = ("neighbour", "uniform")
_EGO_DIM = 3 + 3 + 4 + 1 + NUM_CLASSES  # 24
_REL_DIM = 3 + 3 + 1 + 1 + NUM_CLASSES  # 21
_PROPOSAL_DIM = 3 + 3 + 4 + 1 + (NUM_CLASSES - 1)  # 23: dm, s, r, a, 12 class logits
_UNMATCHED_DIM = 1 + (NUM_CLASSES - 1)  # 13: da, 12 class logits


@dataclass(frozen=True)
class FusionPlan:
    """Who meets whom: hood [N, K] ego -> received within rho, matched [M] received with an ego Gaussian
    within rho. Depends on the means only."""

    hood: Neighbourhood
    matched: Tensor  # [M] bool

    @property
    def changed(self) -> Tensor:
        """[N] bool: ego Gaussians with at least one neighbour."""
        # Neighbours fill each row from slot 0 (nearest first): the first slot says it, and reading one
        # column is 0.4 ms less than reducing all K (twice per fused frame).
        return self.hood.mask[:, 0]


@dataclass(frozen=True)
class FusionOutput:
    """The fused set and how it was formed.

    gaussians: refined ego Gaussians [N] followed by the unmatched received ones; changed: [N] bool, ego
    Gaussians that had a neighbour; neighbours: [N, K] long into received (-1 padded); weights: [N, K]
    pooling weights (rows without neighbours are 0, others sum to 1); n_appended: received Gaussians appended.
    """

    gaussians: Gaussians
    changed: Tensor  # [N]
    neighbours: Tensor  # [N, K]
    weights: Tensor  # [N, K]
    n_appended: int


def confidence(v: Tensor, *, eps: float = 1e-6) -> Tensor:
    """conf(v) = max(v / (1^T v + eps)) over the last axis; v: [..., C] non-negative -> [...]."""
    return (v / (v.sum(dim=-1, keepdim=True) + eps)).amax(dim=-1)


class CrossAgentFusion(nn.Module):
    """The learned fusion module; forward(ego, received) -> Gaussians, both in the ego frame."""

    def __init__(
        self,
        *,
        radius: float = 0.4,
        max_neighbors: int = 32,
        hidden: int = 128,
        attn_dim: int = 32,
        pooling: Literal["attention", "mean"] = "attention",
        extent: tuple[float, float, float] = (20.0, 20.0, 1.6),
        keep_unmatched: bool = True,
        semantic_proposal: Literal["neighbour", "uniform"] = "neighbour",
        refine_unmatched: bool = True,
        absorb_matched: bool = True,
    ) -> None:
        super().__init__()
        if pooling not in ("attention", "mean"):
            raise ValueError(f"pooling must be 'attention' or 'mean', got {pooling!r}")
        if semantic_proposal not in SEMANTIC_PROPOSALS:
            raise ValueError(f"semantic_proposal must be one of {SEMANTIC_PROPOSALS}, got {semantic_proposal!r}")
        self.radius, self.max_neighbors, self.pooling = float(radius), int(max_neighbors), pooling
        self.keep_unmatched = keep_unmatched
        self.semantic_proposal, self.refine_unmatched = semantic_proposal, bool(refine_unmatched)
        self.absorb_matched = bool(absorb_matched)
        if not self.absorb_matched and not (keep_unmatched and self.refine_unmatched):
            raise ValueError("absorb_matched=False keeps the matched received Gaussians beside the unmatched ones: "
                             "it needs keep_unmatched=True and refine_unmatched=True")
        self.attn_dim = attn_dim
        self.register_buffer("extent", torch.tensor(extent, dtype=torch.float32), persistent=False)
        self.mlp = nn.Sequential(  # in-place ReLUs: no [V, hidden] copy each (a Linear's backward needs its input only)
            nn.Linear(_EGO_DIM + _REL_DIM, hidden),
            nn.ReLU(inplace=True),
            nn.Linear(hidden, hidden),
            nn.ReLU(inplace=True),
            nn.Linear(hidden, _PROPOSAL_DIM),
        )
        nn.init.zeros_(self.mlp[-1].weight)
        nn.init.zeros_(self.mlp[-1].bias)
        self.query = nn.Linear(_EGO_DIM, attn_dim)
        self.key = nn.Linear(_REL_DIM, attn_dim)
        if self.refine_unmatched:
            self.unmatched = nn.Sequential(nn.Linear(_EGO_DIM, hidden), nn.ReLU(inplace=True),
                                           nn.Linear(hidden, _UNMATCHED_DIM))
            nn.init.zeros_(self.unmatched[-1].weight)
            nn.init.zeros_(self.unmatched[-1].bias)
        if not self.absorb_matched:
            self.matched = nn.Sequential(nn.Linear(_EGO_DIM, hidden), nn.ReLU(inplace=True),
                                         nn.Linear(hidden, _UNMATCHED_DIM))
            nn.init.zeros_(self.matched[-1].weight)
            nn.init.zeros_(self.matched[-1].bias)

    def config(self) -> dict:
        return {
            "radius": self.radius,
            "max_neighbors": self.max_neighbors,
            "hidden": self.mlp[0].out_features,
            "attn_dim": self.attn_dim,
            "pooling": self.pooling,
            "extent": [float(v) for v in self.extent.tolist()],
            "keep_unmatched": self.keep_unmatched,
            "semantic_proposal": self.semantic_proposal,
            "refine_unmatched": self.refine_unmatched,
            "absorb_matched": self.absorb_matched,
        }

    def _ego_features(self, g: Gaussians) -> Tensor:
        """f_ego = [m, s, r, a, c] -> [N, 24]; means divided by the grid half-extent."""
        sem = g.semantics / (g.semantics.sum(-1, keepdim=True) + 1e-6)
        return torch.cat(
            (g.means / self.extent, g.scales, g.rotations, g.opacities[:, None], sem), dim=-1
        )

    def _rel_features(self, ego: tuple[Tensor, ...], nb: Gaussians) -> Tensor:
        """f_rel = [m_j - m_k, s_j - s_k, |<r_j, r_k>|, a_j, c_j] per pair; ego fields [V, ...], nb [V] -> [V, 21]."""
        means, scales, rots = ego[:3]
        dm = (nb.means - means) / self.radius
        ds = nb.scales - scales
        cos = (nb.rotations * rots).sum(-1, keepdim=True).abs()
        sem = nb.semantics / (nb.semantics.sum(-1, keepdim=True) + 1e-6)
        return torch.cat((dm, ds, cos, nb.opacities[:, None], sem), dim=-1)

    def forward(self, ego: Gaussians, received: Gaussians) -> Gaussians:
        return self.fuse(ego, received).gaussians

    def warm_up(self) -> None:
        """Compile (or load from numba's cache) the neighbour search now, not inside the first frame."""
        from vogs_cp_core._neighbors_numba import warm_up

        warm_up()

    def plan(self, ego: Gaussians, received: Gaussians, *, backend: Backend = "auto") -> FusionPlan:
        """The neighbourhoods of this pair of sets (module docstring); backend: that of the neighbour search."""
        hood, matched = radius_neighbors_and_hits(ego.means, received.means, radius=self.radius,
                                                  max_neighbors=self.max_neighbors, backend=backend)  # matched [M]
        return FusionPlan(hood, matched)

    def fuse(
        self, ego: Gaussians, received: Gaussians, *, plan: FusionPlan | None = None, backend: Backend = "auto"
    ) -> FusionOutput:
        """Fuse received [M] into ego [N]; see FusionOutput. plan: this pair's ``plan``, if already known;
        backend: the neighbour search's, where the plan is computed here."""
        plan = self.plan(ego, received, backend=backend) if plan is None else plan
        hood, changed = plan.hood, plan.changed
        weights, refined, extra = self.refine_parts(ego, received, plan)
        rows = changed.nonzero().squeeze(1)
        out = ego
        if rows.numel() > 0:
            out = Gaussians(*(t.index_put((rows,), r) for t, r in zip(ego.as_tuple(), refined.as_tuple())))
        if extra is not None:
            out = Gaussians.cat([out, extra])
        n_appended = 0 if extra is None else len(extra)
        return FusionOutput(out, changed, hood.index, weights, n_appended)

    def refine_parts(
        self, ego: Gaussians, received: Gaussians, plan: FusionPlan
    ) -> tuple[Tensor, Gaussians, Gaussians | None]:
        """What the fusion computes: (pooling weights [N, K], the refined ego Gaussians that have a neighbour
        [Na] in the order of ``plan.changed.nonzero()``, the kept unmatched received ones or None). The ego
        Gaussians without a neighbour are the rest of the fused set, as given."""
        n, k = len(ego), self.max_neighbors
        changed = plan.changed
        weights = torch.zeros(n, k, dtype=ego.dtype, device=ego.device)
        rows = changed.nonzero().squeeze(1)  # [Na]
        refined = ego[rows]
        if rows.numel() > 0:
            w, refined = self._refine(ego[rows], received, plan.hood.index[rows], plan.hood.mask[rows])
            weights = weights.index_put((rows,), w)
        extra = None
        kept = self.kept_received(plan)
        if kept is not None and len(received) > 0:
            extra = received[kept]  # in the received order
            if self.refine_unmatched and len(extra) > 0:
                extra = self._refine_received(extra, None if self.absorb_matched else plan.matched)
        return weights, refined, extra

    def kept_received(self, plan: FusionPlan) -> Tensor | None:
        """[M] bool: the received Gaussians the fused set appends (in their order), None: none."""
        if not self.keep_unmatched:
            return None
        return torch.ones_like(plan.matched) if not self.absorb_matched else ~plan.matched

    def _refine_received(self, g: Gaussians, matched: Tensor | None = None) -> Gaussians:
        """Opacity and class semantics of kept received Gaussians, residual (geometry kept): the unmatched
        head's, or where ``matched`` ([M] bool) says a Gaussian has an ego partner, the matched head's."""
        f = self._ego_features(g)
        delta = self.unmatched(f)
        if matched is not None and bool(matched.any()):
            delta = torch.where(matched[:, None], self.matched(f), delta)
        da, dc = delta.split((1, NUM_CLASSES - 1), dim=-1)
        opacities = torch.sigmoid(torch.logit(g.opacities.clamp(1e-4, 1 - 1e-4)) + da.squeeze(-1))
        c_cls = refine_semantics(g.semantics[:, : NUM_CLASSES - 1], dc)
        semantics = torch.cat((c_cls, g.semantics[:, NUM_CLASSES - 1:]), dim=-1)
        return Gaussians(g.means, g.scales, g.rotations, opacities, semantics)

    def _refine(self, ego: Gaussians, received: Gaussians, index: Tensor, mask: Tensor) -> tuple[Tensor, Gaussians]:
        """ego [Na], neighbour index/mask [Na, K] into received (each row has >= 1) -> (weights [Na, K], refined [Na]).

        The MLP runs on the V real pairs only (padding to K would multiply its cost by K / mean count).
        """
        na, k = mask.shape
        # Gathers by index_select (as advanced indexing, 4-6x faster on the CPU); a pair's flat slot
        # row * K + slot addresses the [Na, K] tensors.
        flat = mask.reshape(-1).nonzero().squeeze(1)  # [V], grouped by row
        pair_row = torch.div(flat, k, rounding_mode="floor")
        rows_of = lambda t: t.index_select(0, pair_row)  # noqa: E731
        nb = received[index.reshape(-1).index_select(0, flat)]  # [V]
        f_ego = self._ego_features(ego)  # [Na, 24]
        ego_pairs = tuple(map(rows_of, ego.as_tuple()))  # fields [V, ...]
        f_rel = self._rel_features(ego_pairs, nb)  # [V, 21]
        u = self.mlp(torch.cat((rows_of(f_ego), f_rel), dim=-1))  # [V, 23]
        if self.pooling == "attention":
            score = (rows_of(self.query(f_ego)) * self.key(f_rel)).sum(-1) / math.sqrt(self.attn_dim)  # [V]
        else:
            score = torch.zeros_like(u[:, 0])
        logits = torch.full((na * k,), float("-inf"), dtype=u.dtype, device=u.device).index_put((flat,), score)
        w = torch.softmax(logits.view(na, k), dim=1).masked_fill(~mask, 0.0)  # [Na, K]; mean pooling: 1 / count
        w_pair = w.reshape(-1).index_select(0, flat)[:, None]  # [V, 1]

        e_means, e_scales, e_rots, e_opa, _ = ego_pairs
        dm, ds, dr, da, dc = u.split((3, 3, 4, 1, NUM_CLASSES - 1), dim=-1)
        # Proposals per pair, residual around the ego Gaussian and kept in the valid ranges.
        s_star = (e_scales * torch.exp(torch.tanh(ds))).clamp(SCALE_MIN, SCALE_MAX)  # [V, 3]
        r_star = quat_normalize(e_rots + dr)  # [V, 4]
        a_star = torch.sigmoid(torch.logit(e_opa.clamp(1e-4, 1 - 1e-4))[:, None] + da)  # [V, 1]
        if self.semantic_proposal == "neighbour":  # [V, 12], residual around the neighbour's class semantics
            c_cls = refine_semantics(nb.semantics[:, : NUM_CLASSES - 1], dc)
        else:
            c_cls = SEMANTIC_SCALE * torch.nn.functional.softplus(dc)  # the encoder's scale
        c_star = torch.cat((c_cls, torch.zeros_like(c_cls[:, :1])), dim=-1)  # [V, 13], empty channel 0

        def pool(x: Tensor) -> Tensor:  # [V, D] -> [Na, D], weighted sum over each row's pairs
            return torch.zeros(na, x.shape[1], dtype=x.dtype, device=x.device).index_add(0, pair_row, w_pair * x)

        means = ego.means + pool(torch.tanh(dm) * self.radius)
        scales = pool(s_star)
        rotations = quat_canonical(quat_normalize(pool(r_star)))
        opacities = pool(a_star).squeeze(-1)
        c_bar = pool(c_star)  # [Na, 13]
        conf_ego, conf_nb = confidence(ego.semantics), confidence(c_bar)
        alpha = (conf_ego / (conf_ego + conf_nb + 1e-12))[:, None]
        semantics = alpha * ego.semantics + (1 - alpha) * c_bar
        return w, Gaussians(means, scales, rotations, opacities, semantics)


def fuse_variant(
    variant: str,
    ego: Gaussians,
    received: list[Gaussians],
    *,
    fusion: CrossAgentFusion | None = None,
) -> Gaussians:
    """The ego's scene for one evaluated variant; received sets are already in the ego frame.

    single: ego alone; zero-shot and naive: stacking (they differ by the encoder weights that made the
    Gaussians); learned: the fusion module over all received sets stacked.
    """
    if variant not in FUSION_VARIANTS:
        raise ValueError(f"unknown fusion variant {variant!r}; expected one of {FUSION_VARIANTS}")
    if variant == "single" or not received:
        return ego
    stacked = Gaussians.cat(received)
    if variant in ("zero-shot", "naive"):
        return Gaussians.cat([ego, stacked])
    if fusion is None:
        raise ValueError("the learned fusion variant needs a CrossAgentFusion module")
    return fusion(ego, stacked)
