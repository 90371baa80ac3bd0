"""Exact packet sizes and the selection of Gaussians that fits a byte budget.

Sizes count the whole message on the wire: envelope, header, payload and signature. For the
f32, f16 and compact (entropy off) codecs the size is exactly ``fixed + n * bytes_per_gaussian``;
range-coded compact depends on the data, so ``select_for_budget`` searches the count by encoding.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from vogs_cp.protocol import codecs
from vogs_cp.protocol.envelope import _header_of, assemble, encode
from vogs_cp.protocol.messages import KIND_CODES, MAX_INT64, GaussianPacket
from vogs_cp.protocol.names import POLICIES, VIEW_POLICIES
from vogs_cp.protocol.signing import SIGNATURE_BYTES, Signer
from vogs_cp.protocol.visibility import ReceiverView, lacks_order
from vogs_cp_core import Gaussians

_WORST_ID = "x" * 64
_IDENTITY = np.eye(4)


def _template_or_worst(template: GaussianPacket | None) -> GaussianPacket:
    """The packet whose header fields size the header; without one, the largest possible header."""
    if template is not None:
        return template
    big = MAX_INT64
    return GaussianPacket(
        _WORST_ID, _WORST_ID, big, big, big, _IDENTITY, (-1.0,) * 3, (1.0,) * 3, Gaussians.empty()
    )


def _as_template(packet: GaussianPacket | dict | None) -> GaussianPacket | None:
    if packet is None or isinstance(packet, GaussianPacket):
        return packet
    fields = {k: v for k, v in packet.items() if k != "gaussians"}
    return GaussianPacket(**fields, gaussians=Gaussians.empty())


def packet_size(
    n_gaussians: int,
    *,
    codec: str | codecs.CodecSpec,
    template: GaussianPacket | dict | None = None,
    signed: bool = True,
    signer_id: str | None = None,
    **codec_options,
) -> int:
    """Bytes on the wire of a GaussianPacket of n Gaussians (header and signature included).

    Exact given ``template`` (the packet's header fields: sender, receiver, frame, seq,
    t_capture_ns; its gaussians are ignored) and, when signed, ``signer_id`` (default: the
    sender). Without a template it is an upper bound over all headers. For range-coded compact
    it is the size of the raw records, an upper bound too (the encoder sends those when coding
    would not be smaller).
    """
    payload_codec, opts = codecs.resolve(codec, codec_options)
    packet = _template_or_worst(_as_template(template))
    header = _header_of(packet)
    header["codec"] = payload_codec.name
    header["codec_params"] = payload_codec.header_params(opts)
    header["semantic_scale"] = 1.0  # a msgpack float64 whatever its value: 9 bytes
    if signed:
        header["signer"] = signer_id if signer_id is not None else packet.sender
    fixed = len(assemble(KIND_CODES[GaussianPacket], header, [], 0, signed=signed))
    return (
        fixed
        + n_gaussians * payload_codec.bytes_per_gaussian(opts)
        + (SIGNATURE_BYTES if signed else 0)
    )


_VIEW_TERMS = {  # each view policy's terms of visibility.lacks_order
    "lacks": dict(rare=False, size=False),
    "lacks-rare": dict(rare=True, size=False),
    "lacks-rare-size": dict(rare=True, size=True),
}


def rank(
    gaussians: Gaussians,
    policy: str = "confidence",
    *,
    seed: int = 0,
    cell_m: float = 2.0,
    receiver_view: ReceiverView | None = None,
) -> Tensor:
    """All indices [P] (int64) in the order a policy keeps Gaussians, most wanted first.

    confidence: opacity x largest semantic channel, descending (ties by index); random: a seeded
    permutation; stratified: round robin over cells of ``cell_m`` metres in a seeded order, each
    cell giving its most confident Gaussian first, so any prefix covers space evenly; lacks: what
    the receiver cannot see well itself first, by (1 - seen) x confidence (``visibility``; needs
    ``receiver_view``, the gaussians in the receiver's frame); lacks-rare: the same times the
    Gaussian's class rarity in the set (``visibility.class_rarity``); lacks-rare-size (the default): that
    times the sixth root of the Gaussian's volume (``visibility.SIZE_POWER``), what buys the most mIoU
    per byte.
    """
    n = len(gaussians)
    if policy not in POLICIES:
        raise ValueError(f"policy {policy!r} is not one of {POLICIES}")
    if policy in VIEW_POLICIES:
        if receiver_view is None:
            raise ValueError(f"policy {policy!r} needs receiver_view (the receiver's cameras, visibility.camera_view)")
        return lacks_order(gaussians, receiver_view, **_VIEW_TERMS[policy])
    g = gaussians.detach().to("cpu")
    score = (g.opacities * g.semantics.max(dim=1).values).double().numpy() if n else np.zeros(0)
    if policy == "random":
        return torch.randperm(n, generator=torch.Generator().manual_seed(seed))
    by_score = np.argsort(-score, kind="stable")
    if policy == "confidence":
        return torch.from_numpy(by_score.astype(np.int64))
    means = g.means.double().numpy()
    cells = np.floor((means - means.min(axis=0, initial=0.0)) / cell_m).astype(np.int64)  # [P, 3]
    _, cell_id = np.unique(cells, axis=0, return_inverse=True)
    cell_id = cell_id.reshape(-1)
    n_cells = int(cell_id.max()) + 1 if n else 0
    cell_rank = np.random.default_rng(seed).permutation(n_cells)
    order = by_score[np.argsort(cell_id[by_score], kind="stable")]  # by cell, confident first
    first = np.searchsorted(cell_id[order], np.arange(n_cells))
    within = np.arange(n) - first[cell_id[order]]  # position inside its cell
    final = order[np.lexsort((cell_rank[cell_id[order]], within))]
    return torch.from_numpy(final.astype(np.int64))


@dataclass(frozen=True)
class Selection:
    """What ``select_for_budget`` chose: the packet's bytes, ready to send, and the Gaussians in it."""

    data: bytes  # the encoded packet of ``gaussians`` (signed when a signer was given)
    gaussians: Gaussians  # the subset, the input's gaussians[index]
    index: Tensor  # [K] int64, ascending (the input's order kept)


def select_for_budget(
    gaussians: Gaussians,
    budget_bytes: int,
    template: GaussianPacket | dict,
    *,
    policy: str,
    codec: str | codecs.CodecSpec = "f32",
    signer: Signer | None = None,
    seed: int = 0,
    receiver_view: ReceiverView | None = None,
    order: Tensor | None = None,
    **codec_options,
) -> Selection:
    """The largest prefix (by ``policy``, see ``rank``, or by ``order``, a ranking of all the indices
    given instead, such as a study's own; ``policy`` is then not used) whose encoded packet fits
    ``budget_bytes``, and that packet's bytes.

    ``template``: the packet's header fields and ROI (a GaussianPacket, whose gaussians are ignored,
    or a dict of its fields without ``gaussians``). The packet, header and signature included (signed
    with ``signer``, unsigned without), never exceeds the budget, and adding the next Gaussian of the
    ranking would: for codecs of fixed size per Gaussian the budget is short by less than one
    Gaussian's bytes. If even an empty packet does not fit, the selection is empty (its packet over
    the budget: the caller may send nothing). ``receiver_view``: the receiver's cameras, for the
    view policies (``VIEW_POLICIES``: the gaussians must then be in the receiver's frame).
    The packet is encoded once (range-coded compact: the trial encodes of the search, the chosen one
    kept), so a sender sends these bytes instead of encoding the subset again.
    """
    template = _as_template(template)
    signer_id = signer.agent_id if signer is not None else None
    payload_codec, opts = codecs.resolve(codec, codec_options)
    n = len(gaussians)
    if order is None:
        order = rank(gaussians, policy, seed=seed, receiver_view=receiver_view)
    elif order.shape != (n,):
        raise ValueError(f"select_for_budget order must rank all {n} Gaussians, got shape {list(order.shape)}")
    fixed = packet_size(
        0, codec=codec, template=template, signed=signer is not None, signer_id=signer_id, **codec_options
    )
    per = payload_codec.bytes_per_gaussian(opts)
    count = 0 if budget_bytes < fixed else min(n, (budget_bytes - fixed) // per)

    encoded: dict[int, bytes] = {}

    def encode_prefix(k: int) -> bytes:
        if k not in encoded:
            index = torch.sort(order[:k]).values
            encoded[k] = encode(_with(template, gaussians[index]), codec=codec, signer=signer, **codec_options)
        return encoded[k]

    if not payload_codec.sized_by_count(opts) and count < n and budget_bytes >= fixed:
        count = _search_coded(n, count, budget_bytes, lambda k: len(encode_prefix(k)))
    index = torch.sort(order[:count]).values
    return Selection(encode_prefix(count), gaussians[index], index)


def _with(template: GaussianPacket, gaussians: Gaussians) -> GaussianPacket:
    return GaussianPacket(*template.header_fields()[:5], template.sender_pose, template.roi_min, template.roi_max,
                          gaussians)


def _search_coded(n: int, fits: int, budget: int, size_of) -> int:
    """Largest k with size_of(k) <= budget and size_of(k + 1) > budget, given size_of(fits) <= budget.

    The coded size grows almost linearly with k, so each step is a secant through the last two
    counts tried (the empty packet and the full set first), kept strictly inside the bracket
    [fits, n) and rounded down; five to seven encodes for 6,400 Gaussians.
    """
    tried = [(0, size_of(0)), (n, size_of(n))]
    if tried[1][1] <= budget:
        return n
    lo, hi = fits, n  # size(lo) fits, size(hi) does not
    while hi - lo > 1:
        (ka, sa), (kb, sb) = tried[-2], tried[-1]
        k = math.floor(kb + (budget - sb) * (kb - ka) / (sb - sa)) if sb != sa else (lo + hi) // 2
        k = min(max(k, lo + 1), hi - 1)
        size = size_of(k)
        if size <= budget:
            lo = k
        else:
            hi = k
        tried.append((k, size))
    return lo
