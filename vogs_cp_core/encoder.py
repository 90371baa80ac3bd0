"""The image-to-Gaussian encoder (GaussianFormer style): 4 camera images -> P semantic Gaussians.

Pipeline: a small CNN + FPN (``backbone.ImageBackbone``) gives features at strides 4, 8 and 16 for every
camera. P learnable anchor Gaussians (means, scales, rotations, opacities, semantics, and a feature
vector each) go through ``num_blocks`` refinement blocks. A block places keypoints around each
Gaussian (the mean, the 6 ends of its scaled axes, and learned offsets, all scaled by the Gaussian's
scale and turned by its rotation), projects them into every camera with ``lidar_to_image``, samples the
features there (``grid_sample``), weights the samples over cameras, levels and keypoints (a softmax over
the valid ones: points behind a camera or outside its image are masked), updates the Gaussian's feature
(attention-style residual, then an FFN) and from it refines the Gaussian: mean by a bounded residual
(tanh, at most ``max_step_m`` per block), scale in [0.01, 1.8], rotation (normalised quaternion),
opacity (sigmoid) and semantics (10 x softplus over the 12 classes; the empty channel is always 0).

Empty space is the large fixed empty Gaussian of the splatting step; its one learnable number, the weight
of the empty channel, lives here as ``empty_weight`` (initialised at 10).

Inference: ``forward(..., backend=)`` picks how the blocks sample features. "torch" is the eager
reference above (differentiable; the training path). "numba" does keypoints, projection, validity, the
masked softmax, bilinear sampling and the weighted sum of every Gaussian in one compiled loop, each
residual sum with its layer norm in another (``_encoder_numba``; CPU, float32, forward only), and reuses
the first block's image-independent inputs between frames. On the shipped checkpoint its Gaussians are within 2.5e-5 m of "torch" (60 default-scenario
frames); a keypoint within float32 rounding of an image border may be valid on one path only, which
moves that Gaussian by about a millimetre (tests/core/test_encoder.py states the tolerances). "auto", the
default, is "numba" on the CPU when no gradient can be asked for (under ``torch.no_grad()`` or with every
parameter frozen), else "torch". ``warm_up()`` compiles the kernel ahead of the first frame.
``image_features`` and ``gaussians_from(select=)`` are forward's two halves: a sender computes the
first ahead and refines only the anchors whose Gaussians can reach a receiver (``reach_m``).

Supervision: only the Gaussians of the last block are supervised, through the occupancy splatted from
them (cross-entropy + Lovász); the earlier blocks, the anchors, the backbone and ``empty_weight`` learn
through that one loss. Nothing is pretrained.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Literal

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from vogs_cp_core.backbone import ImageBackbone
from vogs_cp_core.gaussians import NUM_CLASSES, SCALE_MAX, SCALE_MIN, Gaussians
from vogs_cp_core.grid import GRID_RANGE_MAX, GRID_RANGE_MIN
from vogs_cp_core.rotations import q2r, quat_canonical, quat_normalize

# Semantics are SEMANTIC_SCALE * softplus(logits): the splatted class logits must be able to outgrow the
# empty Gaussian's weight (about 10 at the start) within a few optimiser steps.
SEMANTIC_SCALE = 10.0
SUPPORTED_NUM_GAUSSIANS = (6400, 25600)
Backend = Literal["auto", "torch", "numba"]
BACKENDS = ("auto", "torch", "numba")
_FIXED_OFFSETS = (
    (0.0, 0.0, 0.0), (1.0, 0.0, 0.0), (-1.0, 0.0, 0.0),
    (0.0, 1.0, 0.0), (0.0, -1.0, 0.0), (0.0, 0.0, 1.0), (0.0, 0.0, -1.0),
)  # fmt: skip


@dataclass(frozen=True)
class EncoderConfig:
    """Sizes of the encoder; JSON-able (stored in checkpoints)."""

    num_gaussians: int = 6400
    embed_dim: int = 64
    num_blocks: int = 3
    num_learned_points: int = 2
    feature_dim: int = 32
    num_cameras: int = 4
    backbone_channels: tuple[int, int, int, int] = (16, 32, 64, 96)
    ffn_ratio: int = 2  # a block's feed-forward width, in embed_dim
    depthwise_backbone: bool = False  # the backbone's 3 x 3 convolutions depthwise-separable (ImageBackbone)
    range_min: tuple[float, float, float] = GRID_RANGE_MIN
    range_max: tuple[float, float, float] = GRID_RANGE_MAX
    init_scale_m: float = 0.35
    max_step_m: float = 2.0
    image_size: tuple[int, int] = (192, 144)  # (width, height) the checkpoint was trained at

    def to_dict(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_dict(d: dict) -> EncoderConfig:
        fields = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
        return EncoderConfig(**fields)


def _inverse_sigmoid(x: Tensor) -> Tensor:
    x = x.clamp(1e-4, 1 - 1e-4)
    return torch.log(x / (1 - x))


class _RefineBlock(nn.Module):
    """One refinement block: keypoints -> sampled image features -> updated feature -> refined Gaussian."""

    def __init__(self, cfg: EncoderConfig) -> None:
        super().__init__()
        c = cfg.embed_dim
        self.num_points = len(_FIXED_OFFSETS) + cfg.num_learned_points
        self.num_levels = len(ImageBackbone.STRIDES)
        self.cfg = cfg
        self.register_buffer("fixed_offsets", torch.tensor(_FIXED_OFFSETS), persistent=False)  # [7, 3]
        self.param_embed = nn.Sequential(nn.Linear(3 + 3 + 4 + 1 + NUM_CLASSES, c), nn.ReLU(inplace=True), nn.Linear(c, c))
        self.learned_offsets = nn.Linear(c, cfg.num_learned_points * 3)
        self.sample_weights = nn.Linear(c, cfg.num_cameras * self.num_levels * self.num_points)
        self.out_proj = nn.Linear(cfg.feature_dim, c)
        self.norm1 = nn.LayerNorm(c)
        hidden = cfg.ffn_ratio * c
        self.ffn = nn.Sequential(nn.Linear(c, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, c))
        self.norm2 = nn.LayerNorm(c)
        # Zero-initialised last layer: an untrained block leaves the Gaussian where it was.
        self.head = nn.Sequential(nn.Linear(c, c), nn.ReLU(inplace=True), nn.Linear(c, 3 + 3 + 4 + 1 + 12))
        nn.init.zeros_(self.head[-1].weight)
        nn.init.zeros_(self.head[-1].bias)
        self.register_buffer("lo", torch.tensor(cfg.range_min), persistent=False)
        self.register_buffer("hi", torch.tensor(cfg.range_max), persistent=False)

    def _param_features(self, means: Tensor, scales: Tensor, rots: Tensor, opa: Tensor, sem: Tensor) -> Tensor:
        unit = (means - self.lo) / (self.hi - self.lo) * 2 - 1  # [B, P, 3] in about [-1, 1]
        return torch.cat((unit, torch.log(scales), rots, opa[..., None], sem), dim=-1)  # [B, P, 24]

    def keypoints(self, feat: Tensor, means: Tensor, scales: Tensor, rots: Tensor) -> Tensor:
        """Keypoints [B, P, K, 3]: offsets in the Gaussian's own frame, scaled by it, turned by its rotation."""
        b, p, _ = means.shape
        learned = torch.tanh(self.learned_offsets(feat)).view(b, p, -1, 3) * 3.0  # [B, P, Kl, 3]
        offsets = torch.cat((self.fixed_offsets.expand(b, p, -1, -1), learned), dim=2)  # [B, P, K, 3]
        local = offsets * scales[:, :, None, :]  # [B, P, K, 3]
        rot = q2r(rots)  # [B, P, 3, 3]
        return means[:, :, None, :] + torch.einsum("bpij,bpkj->bpki", rot, local)

    def sample(
        self,
        feat: Tensor,  # [B, P, C]
        points: Tensor,  # [B, P, K, 3] LiDAR frame
        levels: list[Tensor],  # per level [B, Cf, h, N * w]: the N cameras side by side
        lidar_to_image: Tensor,  # [B, N, 4, 4] to pixels of the [H, W] input images
        image_hw: tuple[int, int],
    ) -> Tensor:
        """Image features at the keypoints, weighted over cameras, levels and keypoints -> [B, P, Cf].

        Only the (keypoint, camera) pairs that project in front of the camera and inside its image are
        sampled; the softmax over cameras x levels x keypoints is taken over those alone.
        """
        b, p, k, _ = points.shape
        n = lidar_to_image.shape[1]
        h_img, w_img = image_hw
        homo = torch.cat((points, torch.ones_like(points[..., :1])), dim=-1).reshape(b, 1, p * k, 4)
        cam = homo @ lidar_to_image.transpose(-1, -2)  # [B, N, P*K, 4]
        depth = cam[..., 2]
        uv = cam[..., :2] / depth.clamp_min(1e-3)[..., None]  # [B, N, P*K, 2] pixels
        valid = (depth > 0.1) & (uv[..., 0] >= 0) & (uv[..., 0] < w_img) & (uv[..., 1] >= 0) & (uv[..., 1] < h_img)
        valid = valid.view(b, n, p, k).permute(0, 2, 1, 3)  # [B, P, N, K]
        uv = uv.view(b, n, p, k, 2).permute(0, 2, 1, 3, 4)  # [B, P, N, K, 2]

        logits = self.sample_weights(feat).view(b, p, n, self.num_levels, k)  # [B, P, N, L, K]
        logits = logits.masked_fill(~valid[:, :, :, None, :], float("-inf")).reshape(b, p, -1)
        seen = valid.flatten(2).any(dim=-1, keepdim=True)  # [B, P, 1]
        weights = torch.softmax(logits.masked_fill(~seen, 0.0), dim=-1)
        weights = weights.masked_fill(~seen, 0.0).view(b, p, n, self.num_levels, k)

        out = []
        for i in range(b):
            pi, ni, ki = valid[i].nonzero(as_tuple=True)  # [V] each
            px = uv[i, pi, ni, ki]  # [V, 2] pixels of the input image
            # Normalised coordinates in the side-by-side image: camera n covers [n / N, (n + 1) / N).
            gx = (ni.to(px.dtype) + px[:, 0] / w_img) / n * 2 - 1
            gy = px[:, 1] / h_img * 2 - 1
            grid = torch.stack((gx, gy), dim=-1).view(1, 1, -1, 2)  # [1, 1, V, 2]
            acc = feat.new_zeros(p, levels[0].shape[1])  # [P, Cf]
            for lvl, fmap in enumerate(levels):
                sampled = F.grid_sample(fmap[i : i + 1], grid, mode="bilinear", align_corners=False)
                w = weights[i, pi, ni, lvl, ki]  # [V]
                acc = acc.index_add(0, pi, sampled.view(fmap.shape[1], -1).t() * w[:, None])  # [V, Cf]
            out.append(acc)
        return torch.stack(out)  # [B, P, Cf]

    def sampling_heads(self, feat: Tensor) -> tuple[Tensor, Tensor]:  # feat [B, P, C]
        """What the compiled sampling reads of the feature: (tanh of the learned offsets [B, P, Kl * 3],
        the sample-weight logits [B, P, N * L * K])."""
        return torch.tanh(self.learned_offsets(feat)), self.sample_weights(feat)

    def sample_compiled(
        self,
        means: Tensor,  # [B, P, 3]
        scales: Tensor,  # [B, P, 3]
        rots: Tensor,  # [B, P, 4]
        heads: tuple[Tensor, Tensor],  # sampling_heads(feat)
        packed,  # _encoder_numba.PackedLevels of the backbone's levels
        lidar_to_image: Tensor,  # [B, N, 4, 4]
        image_hw: tuple[int, int],
    ) -> Tensor:
        """``sample(feat, keypoints(feat, means, scales, rots), ...)`` by the compiled kernel -> [B, P, Cf]
        (CPU, float32, no autograd)."""
        from vogs_cp_core._encoder_numba import sample_features

        learned, logits = heads
        return sample_features(
            means=means, scales=scales, rots=rots, learned=learned, logits=logits, lidar_to_image=lidar_to_image,
            fixed_offsets=self.fixed_offsets, levels=packed, image_hw=image_hw, threads=torch.get_num_threads(),
        )

    def update_compiled(
        self,
        feat: Tensor,  # [B, P, C] embed's output
        state: tuple[Tensor, Tensor, Tensor, Tensor, Tensor],
        sampled: Tensor,  # [B, P, Cf]
    ) -> tuple[Tensor, tuple[Tensor, Tensor, Tensor, Tensor, Tensor]]:
        """``update`` with each residual sum and its layer norm in one compiled pass (CPU, float32, no
        autograd; _encoder_numba.add_layer_norm)."""
        from vogs_cp_core._encoder_numba import add_layer_norm

        feat = add_layer_norm(feat, sampled @ self.out_proj.weight.t(), self.out_proj.bias, self.norm1)
        hidden = F.relu(self.ffn[0](feat), inplace=True)
        feat = add_layer_norm(feat, hidden @ self.ffn[2].weight.t(), self.ffn[2].bias, self.norm2)
        return feat, self.refine_compiled(feat, state)

    def refine_compiled(self, feat: Tensor, state: tuple[Tensor, Tensor, Tensor, Tensor, Tensor]
                        ) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        """``refine`` with the means, scales, rotations and opacities in one compiled pass
        (_encoder_numba.refine_gaussians; CPU, float32, no autograd); the semantics as there."""
        from vogs_cp_core._encoder_numba import refine_gaussians

        delta = self.head(feat)
        means, scales, rots, opa = refine_gaussians(delta, state, step_m=self.cfg.max_step_m, lo=self.lo, hi=self.hi,
                                                    scale_min=SCALE_MIN, scale_max=SCALE_MAX)
        sem_cls = refine_semantics(state[4][..., :12], delta[..., 11:])
        sem = torch.cat((sem_cls, torch.zeros_like(sem_cls[..., :1])), dim=-1)  # [B, P, 13]
        return means, scales, rots, opa, sem

    def embed(self, feat: Tensor, state: tuple[Tensor, Tensor, Tensor, Tensor, Tensor]) -> Tensor:
        """The feature [B, P, C] plus the embedding of the Gaussian's parameters."""
        return feat + self.param_embed(self._param_features(*state))

    def forward(
        self,
        feat: Tensor,  # [B, P, C]
        state: tuple[Tensor, Tensor, Tensor, Tensor, Tensor],
        levels: list[Tensor],  # side_by_side(backbone levels)
        lidar_to_image: Tensor,  # [B, N, 4, 4]
        image_hw: tuple[int, int],
    ) -> tuple[Tensor, tuple[Tensor, Tensor, Tensor, Tensor, Tensor]]:
        """The eager block (differentiable; the reference of forward_compiled)."""
        means, scales, rots = state[:3]
        feat = self.embed(feat, state)
        points = self.keypoints(feat, means, scales, rots)
        sampled = self.sample(feat, points, levels, lidar_to_image, image_hw)  # [B, P, Cf]
        return self.update(feat, state, sampled)

    def forward_compiled(
        self,
        feat: Tensor,  # [B, P, C]
        state: tuple[Tensor, Tensor, Tensor, Tensor, Tensor],
        packed,  # _encoder_numba.PackedLevels
        lidar_to_image: Tensor,  # [B, N, 4, 4]
        image_hw: tuple[int, int],
    ) -> tuple[Tensor, tuple[Tensor, Tensor, Tensor, Tensor, Tensor]]:
        """forward by the compiled kernels (CPU, float32, no autograd)."""
        feat = self.embed(feat, state)
        sampled = self.sample_compiled(*state[:3], self.sampling_heads(feat), packed, lidar_to_image, image_hw)
        return self.update_compiled(feat, state, sampled)

    def update(
        self,
        feat: Tensor,  # [B, P, C] embed's output
        state: tuple[Tensor, Tensor, Tensor, Tensor, Tensor],
        sampled: Tensor,  # [B, P, Cf]
    ) -> tuple[Tensor, tuple[Tensor, Tensor, Tensor, Tensor, Tensor]]:
        """The sampled features -> the new feature and the refined Gaussians."""
        feat = self.norm1(feat + self.out_proj(sampled))
        feat = self.norm2(feat + self.ffn(feat))
        return feat, self.refine(feat, state)

    def refine(self, feat: Tensor, state: tuple[Tensor, Tensor, Tensor, Tensor, Tensor]
               ) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        """The Gaussians refined by the head from the updated feature [B, P, C]."""
        means, scales, rots, opa, sem = state
        d_mean, d_scale, d_rot, d_opa, sem_logits = self.head(feat).split((3, 3, 4, 1, 12), dim=-1)
        means = means + torch.tanh(d_mean) * self.cfg.max_step_m
        means = torch.maximum(torch.minimum(means, self.hi), self.lo)
        span = SCALE_MAX - SCALE_MIN
        scales = SCALE_MIN + span * torch.sigmoid(_inverse_sigmoid((scales - SCALE_MIN) / span) + d_scale)
        rots = quat_normalize(rots + d_rot)
        opa = torch.sigmoid(_inverse_sigmoid(opa) + d_opa.squeeze(-1))
        sem_cls = refine_semantics(sem[..., :12], sem_logits)
        sem = torch.cat((sem_cls, torch.zeros_like(sem_cls[..., :1])), dim=-1)  # [B, P, 13]
        return means, scales, rots, opa, sem


def _inverse_softplus(y: Tensor) -> Tensor:
    y = y.clamp_min(1e-4)
    return y + torch.log(-torch.expm1(-y))


def refine_semantics(sem_cls: Tensor, delta: Tensor) -> Tensor:
    """Class semantics [..., 12] moved by delta [..., 12] in the encoder's softplus space:
    SEMANTIC_SCALE softplus(softplus^-1(sem_cls / SEMANTIC_SCALE) + delta); delta 0 keeps them (floored at
    1e-3). The encoder's refinement blocks and the fusion's residual heads share it."""
    return SEMANTIC_SCALE * F.softplus(_inverse_softplus(sem_cls / SEMANTIC_SCALE) + delta)


@dataclass(frozen=True)
class ImageFeatures:
    """``GaussianEncoder.image_features``: the backbone's levels of B frames, as the backend samples them."""

    backend: str  # "torch" or "numba"
    levels: object  # side_by_side levels (torch) or _encoder_numba.PackedLevels (numba)
    lidar_to_image: Tensor  # [B, N, 4, 4] to pixels of the trained image size
    image_hw: tuple[int, int]
    batch: int


def _anchor_index(select: Tensor, num_anchors: int) -> Tensor:
    """A bool mask [P] or anchor indices -> sorted unique int64 indices."""
    if select.dtype == torch.bool:
        if tuple(select.shape) != (num_anchors,):
            raise ValueError(f"select must be a bool mask [{num_anchors}] or anchor indices, got {list(select.shape)}")
        return select.nonzero().squeeze(1)
    index = torch.unique(select.long().reshape(-1))  # sorted
    if len(index) and (int(index[0]) < 0 or int(index[-1]) >= num_anchors):
        raise ValueError(f"select holds anchor indices outside 0..{num_anchors - 1}")
    return index


class GaussianEncoder(nn.Module):
    """forward(images [B, N, 3, H, W] in [0, 1], lidar_to_image [B, N, 4, 4]) -> list of B Gaussians (LiDAR frame).

    ``lidar_to_image`` maps homogeneous LiDAR points to homogeneous pixel coordinates (u z, v z, z, 1) of
    the images as given, OpenCV axes: the dataset's intrinsic @ axis swap @ inv(camera_to_lidar). Images of
    another size than ``cfg.image_size`` are resized to it first (and the matrices rescaled), so an agent
    may pass the full 800 x 600 frames.
    """

    def __init__(self, cfg: EncoderConfig | None = None) -> None:
        super().__init__()
        cfg = cfg or EncoderConfig()
        if cfg.num_gaussians < 1:
            raise ValueError(f"EncoderConfig.num_gaussians must be >= 1, got {cfg.num_gaussians}")
        self.cfg = cfg
        c, p = cfg.embed_dim, cfg.num_gaussians
        self.backbone = ImageBackbone(channels=cfg.backbone_channels, out_channels=cfg.feature_dim,
                                      depthwise=cfg.depthwise_backbone)
        gen = torch.Generator().manual_seed(0)
        unit = torch.rand(p, 3, generator=gen) * 0.96 + 0.02
        self.anchor_means = nn.Parameter(_inverse_sigmoid(unit))  # [P, 3], sigmoid -> unit box
        self.anchor_scales = nn.Parameter(torch.full((p, 3), _scale_to_raw(cfg.init_scale_m)))  # [P, 3]
        self.anchor_rots = nn.Parameter(torch.tensor([1.0, 0.0, 0.0, 0.0]).repeat(p, 1))  # [P, 4]
        self.anchor_opacity = nn.Parameter(torch.full((p,), float(_inverse_sigmoid(torch.tensor(0.1)))))  # [P]
        self.anchor_semantics = nn.Parameter(torch.zeros(p, 12))  # [P, 12] softplus logits
        self.anchor_feat = nn.Parameter(torch.randn(p, c, generator=gen) * 0.02)  # [P, C]
        self.blocks = nn.ModuleList([_RefineBlock(cfg) for _ in range(cfg.num_blocks)])
        self.empty_weight = nn.Parameter(torch.tensor(10.0))
        self.register_buffer("lo", torch.tensor(cfg.range_min), persistent=False)
        self.register_buffer("hi", torch.tensor(cfg.range_max), persistent=False)

    def _anchors(self, b: int) -> tuple[Tensor, tuple[Tensor, Tensor, Tensor, Tensor, Tensor]]:
        means = self.lo + (self.hi - self.lo) * torch.sigmoid(self.anchor_means)  # [P, 3]
        span = SCALE_MAX - SCALE_MIN
        scales = SCALE_MIN + span * torch.sigmoid(self.anchor_scales)
        rots = quat_normalize(self.anchor_rots)
        opa = torch.sigmoid(self.anchor_opacity)
        sem_cls = SEMANTIC_SCALE * F.softplus(self.anchor_semantics)
        sem = torch.cat((sem_cls, torch.zeros_like(sem_cls[:, :1])), dim=-1)  # [P, 13]
        expand = lambda t: t.unsqueeze(0).expand(b, *t.shape)  # noqa: E731
        state = tuple(expand(t) for t in (means, scales, rots, opa, sem))
        return expand(self.anchor_feat), state

    def _to_trained_size(self, images: Tensor, lidar_to_image: Tensor) -> tuple[Tensor, Tensor]:
        """Resize images [B, N, 3, H, W] to cfg.image_size and rescale lidar_to_image [B, N, 4, 4] to match."""
        b, n, _, h, w = images.shape
        tw, th = self.cfg.image_size
        if (w, h) == (tw, th):
            return images, lidar_to_image
        resized = F.interpolate(images.reshape(b * n, 3, h, w), size=(th, tw), mode="bilinear", antialias=True,
                                align_corners=False).view(b, n, 3, th, tw)
        rows = lidar_to_image.new_tensor([tw / w, th / h, 1.0, 1.0]).view(4, 1)
        return resized, lidar_to_image * rows

    def forward(self, images: Tensor, lidar_to_image: Tensor, *, backend: Backend = "auto",
                select: Tensor | None = None) -> list[Gaussians]:
        """backend: "torch" (eager, differentiable: the reference and the training path), "numba" (the
        refinement blocks' feature sampling by one compiled kernel; CPU, forward only) or "auto" (numba
        on the CPU when no gradient can be asked for: under torch.no_grad(), or nothing requires grad).
        select: refine only these anchors (``gaussians_from``)."""
        return self.gaussians_from(self.image_features(images, lidar_to_image, backend=backend), select=select)

    def image_features(self, images: Tensor, lidar_to_image: Tensor, *, backend: Backend = "auto") -> ImageFeatures:
        """The first half of forward: the images' feature pyramid, laid out for the backend's sampling.
        It does not depend on the anchors, so a caller may compute it before it knows which it needs."""
        if images.dim() != 5 or images.shape[2] != 3:
            raise ValueError(f"images must be [B, N, 3, H, W], got {list(images.shape)}")
        b, n, _, h, w = images.shape
        if tuple(lidar_to_image.shape) != (b, n, 4, 4):
            raise ValueError(f"lidar_to_image must be [{b}, {n}, 4, 4] for these images, got {list(lidar_to_image.shape)}")
        if n != self.cfg.num_cameras:
            raise ValueError(f"the encoder was built for {self.cfg.num_cameras} cameras, got {n}")
        chosen = self.choose_backend(images, backend)
        images, lidar_to_image = self._to_trained_size(images, lidar_to_image)
        h, w = images.shape[-2:]
        levels = self.backbone(images.reshape(b * n, 3, h, w))  # per level [B * N, C, h_l, w_l]
        if chosen == "numba":
            from vogs_cp_core._encoder_numba import pack_levels

            levels = pack_levels(levels, n)
        else:
            levels = side_by_side(levels, n)
        return ImageFeatures(chosen, levels, lidar_to_image.to(images.dtype), (h, w), b)

    def gaussians_from(self, features: ImageFeatures, *, select: Tensor | None = None) -> list[Gaussians]:
        """The second half of forward: the refinement blocks over the image features -> B Gaussians.

        select: a bool mask [P] or the indices of the anchors to refine (None: all of them); the Gaussians
        come in anchor order, the same as forward's of those anchors (every anchor is refined on its own:
        its Gaussian depends on nothing of the others, up to float32 rounding in the batched products).
        ``anchor_positions`` and ``reach_m`` tell where an anchor's Gaussian can end up."""
        b, (h, w), l2i = features.batch, features.image_hw, features.lidar_to_image
        index = None if select is None else _anchor_index(select, self.cfg.num_gaussians)
        if index is not None and len(index) == 0:  # nothing to refine (no receiver's ROI reaches an anchor)
            return [Gaussians.empty(dtype=l2i.dtype, device=l2i.device) for _ in range(b)]
        pick = (lambda t: t) if index is None else (lambda t: t.index_select(1, index.to(t.device)))  # noqa: E731
        if features.backend == "numba":
            # The first block's inputs up to its sampling depend on the parameters alone.
            state, feat, heads = self._first_block_inputs()
            batch = lambda t: pick(t).expand(b, -1, *t.shape[2:])  # noqa: E731
            state, feat, heads = tuple(map(batch, state)), batch(feat), tuple(map(batch, heads))
            first = self.blocks[0]
            sampled = first.sample_compiled(*state[:3], heads, features.levels, l2i, (h, w))
            feat, state = first.update_compiled(feat, state, sampled)
            for block in self.blocks[1:]:
                feat, state = block.forward_compiled(feat, state, features.levels, l2i, (h, w))
        else:
            feat, state = self._anchors(b)
            feat, state = pick(feat), tuple(map(pick, state))
            for block in self.blocks:
                feat, state = block(feat, state, features.levels, l2i, (h, w))
        means, scales, rots, opa, sem = state
        rots = quat_canonical(rots)
        return [Gaussians(means[i], scales[i], rots[i], opa[i], sem[i]) for i in range(b)]

    @property
    def reach_m(self) -> float:
        """How far, on each axis of the LiDAR frame, a Gaussian's mean can end up from its anchor: each
        block moves it by at most max_step_m per axis (a tanh step), then clamps it into the range."""
        return self.cfg.num_blocks * self.cfg.max_step_m

    def anchor_positions(self) -> Tensor:
        """The anchors' means [P, 3] in the LiDAR frame, where the blocks start from (no gradient)."""
        with torch.no_grad():
            return self.lo + (self.hi - self.lo) * torch.sigmoid(self.anchor_means)

    def _first_block_inputs(self) -> tuple[tuple[Tensor, ...], Tensor, tuple[Tensor, Tensor]]:
        """(the anchors' state, the first block's embedded feature [1, P, C], its sampling heads), batch 1,
        for the compiled path: computed once and kept while no parameter changes (same storage, same
        version counter, which every in-place update such as an optimiser step or load_state_dict bumps).
        The key covers the parameters those inputs read (walking every parameter of the model took 0.35 ms
        a frame)."""
        first = self.blocks[0]
        used = (self.anchor_means, self.anchor_scales, self.anchor_rots, self.anchor_opacity, self.anchor_semantics,
                self.anchor_feat, *first.param_embed.parameters(), *first.learned_offsets.parameters(),
                *first.sample_weights.parameters())
        key = tuple((p.data_ptr(), p._version) for p in used)
        cached = getattr(self, "_first_cache", None)
        if cached is None or cached[0] != key:
            feat, state = self._anchors(1)
            feat = self.blocks[0].embed(feat, state)
            cached = (key, (state, feat, self.blocks[0].sampling_heads(feat)))
            self._first_cache = cached
        return cached[1]

    def warm_up(self, *, full: bool = False) -> None:
        """Compile (or load from numba's cache) the kernel that forward will run on the CPU at the current
        torch.get_num_threads(), so that a live agent's first frame leaves the JIT out. ``full``: then run
        one inference on a blank frame of the trained size, which also builds what torch makes on a first
        call (the convolutions' kernels, the first block's anchor cache, the allocator's blocks): a live
        agent's first frame took 4x its later ones without it."""
        from vogs_cp_core._encoder_numba import warm_up

        device = next(self.parameters()).device
        if device.type == "cpu":
            warm_up(threads=torch.get_num_threads())
        if full:
            width, height = self.cfg.image_size
            images = torch.zeros(1, self.cfg.num_cameras, 3, height, width, device=device)
            with torch.no_grad():
                self(images, blank_cameras(self.cfg.num_cameras, width, height).to(device)[None])

    def choose_backend(self, images: Tensor, backend: str = "auto") -> str:
        """The backend forward(images, ..., backend=backend) runs: "torch" or "numba"."""
        if backend not in BACKENDS:
            raise ValueError(f"encoder backend must be one of {BACKENDS}, got {backend!r}")
        wants_grad = torch.is_grad_enabled() and (
            images.requires_grad or any(p.requires_grad for p in self.parameters())
        )
        if backend == "numba":
            if wants_grad:
                raise ValueError("encoder backend 'numba' is forward only: gradients are enabled, use backend "
                                 "'torch' or torch.no_grad()")
            if images.device.type != "cpu" or images.dtype != torch.float32:
                raise ValueError(f"encoder backend 'numba' runs on float32 CPU images, got {images.dtype} on "
                                 f"{images.device}")
            return "numba"
        if backend == "auto" and not wants_grad and images.device.type == "cpu" and images.dtype == torch.float32:
            return "numba"
        return "torch"


def blank_cameras(num_cameras: int, width: int, height: int) -> Tensor:
    """lidar_to_image [N, 4, 4] of N pinhole cameras at the LiDAR's origin, 90 degrees of field of view,
    looking out at yaw 0, 90, 180 and 270 degrees, ...: what a warm-up projects into (its points land
    in the images, so every part of the sampling runs)."""
    focal = width / 2.0
    k = torch.tensor([[focal, 0.0, width / 2.0, 0.0], [0.0, focal, height / 2.0, 0.0], [0.0, 0.0, 1.0, 0.0],
                      [0.0, 0.0, 0.0, 1.0]])
    out = []
    for n in range(num_cameras):
        yaw = 2.0 * math.pi * n / num_cameras
        c, s = math.cos(yaw), math.sin(yaw)
        # LiDAR (x forward, y left, z up) -> camera (x right, y down, z forward), rotated by -yaw
        to_cam = torch.tensor([[s, -c, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [c, s, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
        out.append(k @ to_cam)
    return torch.stack(out)


def side_by_side(levels: list[Tensor], num_cameras: int) -> list[Tensor]:
    """Backbone levels, each [B * N, Cf, h, w] -> each [B, Cf, h, N * w]: the cameras side by side, so
    that one grid_sample per level serves all of them (the torch path's layout)."""
    out = []
    for f in levels:
        bn, c, h, w = f.shape
        out.append(f.view(bn // num_cameras, num_cameras, c, h, w).permute(0, 2, 3, 1, 4).reshape(
            bn // num_cameras, c, h, num_cameras * w))
    return out


def _scale_to_raw(scale_m: float) -> float:
    unit = (scale_m - SCALE_MIN) / (SCALE_MAX - SCALE_MIN)
    return float(_inverse_sigmoid(torch.tensor(unit)))
