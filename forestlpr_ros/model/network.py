"""The ForestLPR descriptor network (Shen et al., CVPR 2025, Sec. 3.3-3.4).

A stack of ``S`` BEV density slices ``(B, S, H, W)`` in [0, 1] becomes one L2-normalised
global descriptor ``(B, D)``:

1. **Input layer.** A pixel-wise linear layer (a 1 x 1 convolution, 1 -> 3 channels) adapts
   the 1-channel BEV image to the 3-channel patch embedding of DeiT, so that ImageNet DeiT
   weights (timm layout) can be loaded unchanged (paper: "an extra linear layer before the
   encoder ... to match the input size"). It starts as the ImageNet normalisation of a grey
   image, ``(I - mean_c) / std_c``. Images whose size is not ``image_size`` are resized
   bilinearly first (the paper upsamples the 120 x 120 grid to 480 x 480).
2. **Extraction block.** A DeiT backbone (timm ``VisionTransformerDistilled``: patch
   embedding, [class] and [distillation] tokens, learned position embedding, pre-norm
   blocks), shared by all slices, which run through it as one batch of ``B * S`` images.
3. **Multi-level tokens.** The outputs of the layers ``levels`` (1-based; paper 2, 7, 12)
   are concatenated per token -> ``P`` of shape ``(N + 2, 3C)``. Each level goes through
   the backbone's final LayerNorm first (timm ``forward_intermediates(norm=True)``): the
   residual stream grows with depth, and without a common normalisation the last level
   would dominate ``L2Norm(G*)``; the layer-12 tokens are then exactly DeiT's output
   tokens, and the norm's ImageNet weights are reused.
4. **Multi-BEV interaction** per token ``i`` over slices ``j``:
   ``dP_i = P_i - mean_j P_ij``, ``w_i = softmax_j(dP_i W_a)``, ``P^w_i = w_i^T P_i``,
   ``W_a`` in R^{3C x 1}. ``W_a`` starts at zero (the first forward is the mean over slices).
5. **Aggregation.** ``G* = concat(P^w[cls], P^w[dist], GeM(P^w[patches]))`` in R^{9C},
   ``G = L2Norm(L2Norm(G*) W_g)``, ``W_g`` in R^{9C x D} (no bias, as in the paper).
   GeM has a learnable exponent ``p`` and, like the standard GeM (Radenovic et al.), clamps
   its input at ``eps`` so that ``x ** p`` is defined; LayerNorm'd tokens have negative
   entries, which therefore contribute ``eps`` (see :class:`GeM`).

Stem (``config.stem``): ``patch`` is DeiT's patch embedding (one ``p x p`` stride-``p``
convolution), the paper's. ``conv`` replaces it by :class:`ConvStem`, a few small
convolutions that reach the same token grid; early convolutions make a ViT trained from
scratch far less data-hungry (Xiao et al., "Early convolutions help transformers see
better", NeurIPS 2021), the case of the ``cpu`` preset, which has no ImageNet weights to
start from. Tokens, levels, interaction and aggregation are unchanged.

``polar`` (:class:`PolarStem`) makes the descriptor invariant to yaw by construction, the
way Scan Context is matched by its column shift: the Cartesian BEV is resampled on rings x
sectors about the sensor, the patch embedding reads that polar image (one token per ring
and sector), and positions are told by the ring only (a learned embedding per ring, added in
the stem; the backbone's absolute position embedding becomes one vector shared by every
token). Between tokens, attention gets a learned bias that depends only on the two rings and
on the circular sector offset (:class:`CircularAzimuthBias`), so the network still knows
which sectors are neighbours. A rotation by a whole number of sectors is then a cyclic
shift of the tokens, which changes no token's ring, no pair's offset and no pooled value:
the descriptor is unchanged. Rotations in between move content within a sector only.
``pooling='rings'`` (polar only) adds :class:`RingPooling`'s per-ring summaries through a
second projection that starts at zero: ``G = L2Norm(L2Norm(G*) W_g + L2Norm(R) W_r)``.
``whitening``: ``G' = L2Norm(P (G - m))`` with the mean ``m`` and matrix ``P`` fitted after
training on matching pairs of the training worlds (forestlpr_ros.training.whitening): the
directions in which views of one place differ are shrunk, the rest spread.

Variants (``config.variant``, paper Table 4 ablation):

- ``paper``: the above.
- ``no_interaction``: weights from ``P`` instead of ``P - mean_j P`` ("w/o interaction").
  Note that with the paper's purely linear ``W_a`` the two are *mathematically identical*:
  ``(P_j - mean_k P_k) W_a = P_j W_a - const`` and softmax is shift-invariant. The variant is
  kept because the paper compares it; with equal weights it gives equal descriptors up to
  rounding (test_model.py checks this).
- ``maxpool``: element-wise max over slices instead of the weighting ("w/o weighting").
- ``concat``: the slices are the ``S`` input channels of one image; the input layer maps
  ``S -> 3`` channels ("concatenation input"); no interaction.
- ``single``: one BEV of the whole band (training stage 1 and the "single BEV" ablation).
  With ``S == 1`` the input is used as it is (the exact single-band BEV from
  ``bev.num_slices = 1``). With ``S > 1`` the slices are merged by the per-pixel maximum,
  re-normalised to [0, 1] per image: the true single image is ``log(1 + sum_j c_j)``, which
  lies within ``[max_j log(1 + c_j), max_j log(1 + c_j) + log S]``, so the maximum of the
  log-density slices is the closest merge available without the raw counts.
"""

from __future__ import annotations

import functools
import math

import torch
import torch.nn.functional as F
from torch import nn

from forestlpr_ros.config import ModelConfig
from forestlpr_ros.errors import BadConfig
from forestlpr_ros.model.timm_compat import import_timm

# ImageNet normalisation (timm.data.IMAGENET_DEFAULT_MEAN / _STD), the input DeiT expects.
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
BACKBONE_CHANNELS = 3
# the spectrum head's tensors: buffers fitted on the frozen network
# (training.spectrum_head), or trained with it (training.train_head)
HEAD_TENSORS = (
    'spectrum_projection',
    'spectrum_bias',
    'spectrum_reduce_weight',
    'spectrum_reduce_bias',
)


class MultiBevInteraction(nn.Module):
    """Per-token softmax weighting over slices (paper Eq. 2-4).

    ``forward(tokens (B, S, T, F)) -> (B, T, F)``; ``slice_weights`` gives ``(B, S, T)``.
    ``subtract_mean=False`` is the "w/o interaction" ablation (weights from ``P``).
    """

    def __init__(self, feature_dim: int, subtract_mean: bool = True) -> None:
        super().__init__()
        self.subtract_mean = subtract_mean
        # W_a in R^{F x 1}; a bias would cancel in the softmax.
        self.score = nn.Linear(feature_dim, 1, bias=False)
        nn.init.zeros_(self.score.weight)

    def slice_weights(self, tokens: torch.Tensor) -> torch.Tensor:
        relative = tokens - tokens.mean(dim=1, keepdim=True) if self.subtract_mean else tokens
        return torch.softmax(self.score(relative).squeeze(-1), dim=1)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        weights = self.slice_weights(tokens)
        return torch.einsum('bst,bstf->btf', weights, tokens)


class GeM(nn.Module):
    """Generalised mean pooling over tokens with a learnable exponent.

    ``forward(tokens (B, N, F)) -> (B, F)`` = ``mean_n(clamp(x, eps) ** p) ** (1 / p)``.
    The clamp is the standard GeM's (Radenovic et al. 2018): ``x ** p`` for a learnable real
    ``p`` is only defined for ``x > 0``. Pooling over all patch tokens makes the result
    independent of the order of the patches, the paper's argument for yaw invariance.
    """

    def __init__(self, p: float = 3.0, eps: float = 1e-6) -> None:
        super().__init__()
        self.p = nn.Parameter(torch.tensor([float(p)]))
        self.eps = eps
        #: ``x ** p`` as ``exp(p log x)``: ~3x faster on the CPU, equal to ~1e-7 but not to
        #: the bit, so only the inference paths set it (training and the fits keep pow).
        self.exp_log = False

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        p = self.p
        clamped = tokens.clamp(min=self.eps)
        powered = torch.exp(torch.log(clamped) * p) if self.exp_log else clamped.pow(p)
        return powered.mean(dim=1).pow(1.0 / p)


class RingPooling(nn.Module):
    """Per-ring summaries of ring-major polar patch tokens ``(B, R * S, F)`` -> ``(B, R * E)``.

    GeM over every patch keeps *what* is in the submap and forgets *where*: two places with
    the same trees at other ranges look alike. Scan Context keeps the range (its ring key);
    this does the same with learned features: a shared linear map reduces each token to
    ``reduced`` channels, then per ring and channel the mean and maximum over the sectors and
    the magnitudes of the first ``frequencies`` circular harmonics over the sectors (how the
    feature varies around the ring, not where it starts). A cyclic shift of the sectors (a
    yaw by whole sectors) changes none of them. ``E = reduced * (2 + frequencies)``.
    """

    def __init__(
        self, token_dim: int, rings: int, sectors: int, reduced: int = 32, frequencies: int = 2
    ) -> None:
        super().__init__()
        if frequencies > sectors // 2:
            raise BadConfig(f'{frequencies!r} harmonics need at least {2 * frequencies} sectors')
        self.rings, self.sectors, self.frequencies = rings, sectors, frequencies
        self.reduce = nn.Linear(token_dim, reduced)
        self.output_dim = rings * reduced * (2 + frequencies)

    def forward(self, patches: torch.Tensor, keep: torch.Tensor | None = None) -> torch.Tensor:
        """``keep`` ``(B, R * S)`` 1 / 0: the tokens read (the others count as zero after
        the reduction)."""
        batch = patches.shape[0]
        x = _kept(self.reduce(patches), keep).reshape(batch, self.rings, self.sectors, -1)
        parts = [x.mean(dim=2), x.amax(dim=2)]
        if self.frequencies:
            angle = torch.arange(self.sectors, device=x.device, dtype=torch.float32)
            angle = angle * (2.0 * math.pi / self.sectors)
            k = torch.arange(1, self.frequencies + 1, device=x.device, dtype=torch.float32)
            phase = k[:, None] * angle[None, :]  # (K, S)
            cos = torch.cos(phase).to(x.dtype) / self.sectors
            sin = torch.sin(phase).to(x.dtype) / self.sectors
            real = torch.einsum('ks,brsc->brkc', cos, x)
            imag = torch.einsum('ks,brsc->brkc', sin, x)
            magnitude = (real.square() + imag.square() + 1e-12).sqrt()
            parts.append(magnitude.flatten(2))
        return torch.cat(parts, dim=-1).flatten(1)

    def spectrum_dim(self, harmonics: int) -> int:
        return self.rings * (harmonics + 1) * self.reduce.out_features

    def spectrum(
        self,
        patches: torch.Tensor,
        harmonics: int,
        reduction: tuple[torch.Tensor, torch.Tensor] | None = None,
        keep: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """``(B, R * S, F)`` -> ``(B, R * (K + 1) * E)`` unit rows: per ring and reduced
        channel the magnitudes of circular harmonics 0..K over the sectors. The mean and the
        first harmonics above summarise a ring; the higher ones keep how its content is laid
        out around the sensor (trunks every 60 degrees or one cluster), which tells apart two
        places of one forest a few metres apart, where GeM sees the same trees. ``reduction``
        (weight (E, F), bias (E,)): another reduction of the tokens than :attr:`reduce`;
        ``keep`` as in :meth:`forward`."""
        batch = patches.shape[0]
        if reduction is None:
            x = self.reduce(patches)
        else:
            weight, bias = reduction
            x = F.linear(patches, weight.to(patches.dtype), bias.to(patches.dtype))
        x = _kept(x, keep).reshape(batch, self.rings, self.sectors, -1)
        spectra = torch.fft.rfft(x.float(), dim=2)[:, :, : harmonics + 1].abs()
        return F.normalize(spectra.flatten(1), dim=-1).to(patches.dtype)


def _kept(tokens: torch.Tensor, keep: torch.Tensor | None) -> torch.Tensor:
    """``(B, N, F)`` tokens with those where ``keep`` ``(B, N)`` is 0 set to zero."""
    return tokens if keep is None else tokens * keep.to(tokens.dtype)[..., None]


def merge_slices(slices: torch.Tensor) -> torch.Tensor:
    """``(B, S, H, W)`` -> ``(B, 1, H, W)``: per-pixel max over slices, min-max to [0, 1].

    The ``single`` variant's BEV of the whole band when only the slices are available (see
    the module docstring for why the maximum).
    """
    merged = slices.amax(dim=1, keepdim=True)
    low = merged.amin(dim=(2, 3), keepdim=True)
    high = merged.amax(dim=(2, 3), keepdim=True)
    return (merged - low) / (high - low).clamp(min=1e-12)


class ConvStem(nn.Module):
    """``(M, 3, H, W)`` -> ``(M, C, H / p, W / p)``: the patch embedding's output grid.

    A 3 x 3 stride-2 convolution to C / 8 channels, a 3 x 3 convolution to C / 4, then a
    ``p / 2`` stride-``p / 2`` convolution to C (an odd patch: 3 x 3 stride 1, then ``p`` x
    ``p`` stride ``p``), GELU between. Widths stay small so that the stem costs about a
    tenth of the 12 transformer layers at the ``cpu`` preset's 144 tokens.
    """

    def __init__(self, in_channels: int, embed_dim: int, patch_size: int) -> None:
        super().__init__()
        narrow, middle = max(embed_dim // 8, 8), max(embed_dim // 4, 8)
        first_stride = 2 if patch_size % 2 == 0 else 1
        last = patch_size // first_stride
        self.layers = nn.Sequential(
            nn.Conv2d(in_channels, narrow, 3, stride=first_stride, padding=1),
            nn.GELU(),
            nn.Conv2d(narrow, middle, 3, stride=1, padding=1),
            nn.GELU(),
            nn.Conv2d(middle, embed_dim, last, stride=last),
        )

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.layers(images)


@functools.lru_cache(maxsize=8)
def polar_sampling_grid(size: int, supersample: int, device: torch.device) -> torch.Tensor:
    """``(1, size, size * supersample, 2)`` ``grid_sample`` coordinates: row ``i`` is the
    ring at radius ``(i + 0.5) / size`` of the half width, column ``j`` the bearing
    ``2 pi (j + 0.5) / (size * supersample)`` (x right, y down, as the BEV grid).

    Made on first use per device, not held as a buffer: a checkpoint is loaded onto the meta
    device and would leave a buffer unset; normal tensors even under ``inference_mode``, so
    that a later training step may save them for backward."""
    with torch.inference_mode(False):
        radius = (torch.arange(size, dtype=torch.float64) + 0.5) / size
        columns = size * supersample
        bearing = 2.0 * math.pi * (torch.arange(columns, dtype=torch.float64) + 0.5) / columns
        x = radius[:, None] * torch.cos(bearing)[None, :]
        y = radius[:, None] * torch.sin(bearing)[None, :]
        return torch.stack([x, y], dim=-1)[None].float().to(device)


@functools.lru_cache(maxsize=8)
def harmonic_weights(
    size: int, order: int, device: torch.device
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(size, size)`` cos and sin of ``order`` x the bearing of every cell of a BEV grid
    (x right, y down, as :func:`transform_images`), zero outside the inscribed disc (what the
    polar stem reads) and within 4 cells of the centre (the sensor's own blind spot, where a
    cell spans all bearings). Made once per device, as above."""
    with torch.inference_mode(False):
        centre = torch.arange(size, dtype=torch.float64) - (size - 1) / 2.0
        y, x = torch.meshgrid(centre, centre, indexing='ij')
        bearing, radius = torch.atan2(y, x), torch.hypot(x, y)
        inside = ((radius >= 4.0) & (radius <= size / 2.0)).double()
        cos, sin = inside * torch.cos(order * bearing), inside * torch.sin(order * bearing)
        return cos.float().to(device), sin.float().to(device)


@functools.lru_cache(maxsize=8)
def side_view_mask(size: int, blank_deg: float, device: torch.device) -> torch.Tensor:
    """``(size, size)`` 1 / 0 mask of a BEV grid that blanks the cells whose bearing lies
    within half ``blank_deg`` of straight ahead or straight behind (the grid's rows run from
    the front edge to the rear one, see forestlpr_ros.bev.density); made once per device."""
    with torch.inference_mode(False):
        centre = torch.arange(size, dtype=torch.float64) - (size - 1) / 2.0
        rows, cols = torch.meshgrid(centre, centre, indexing='ij')
        off_axis = torch.atan2(cols.abs(), rows.abs())
        return (off_axis >= math.radians(blank_deg) / 2.0).float().to(device)


def canonical_angles(slices: torch.Tensor, order: int) -> torch.Tensor:
    """``(B, S, G, G)`` -> ``(B,)`` the turn (rad, within +-pi / order) that brings the phase
    of the slices' summed density's ``order``-th angular harmonic to zero under
    :func:`transform_images`. A turned view gives its own turn back plus the same canonical
    angle, up to a multiple of ``2 pi / order``."""
    cos, sin = harmonic_weights(slices.shape[-1], order, slices.device)
    density = slices.float().sum(dim=1)
    real = (density * cos).sum(dim=(-1, -2))
    imaginary = (density * sin).sum(dim=(-1, -2))
    return torch.atan2(imaginary, real) / order


@functools.lru_cache(maxsize=8)
def circular_token_indices(
    rings: int, sectors: int, device: torch.device
) -> tuple[torch.Tensor, torch.Tensor]:
    """Ring-major tokens ``(r, s)``: each token's ring ``(T,)`` and every pair's circular
    sector offset ``(s' - s) mod S`` ``(T, T)`` (made once per device, as above)."""
    with torch.inference_mode(False):
        ring = torch.arange(rings).repeat_interleave(sectors)
        sector = torch.arange(sectors).repeat(rings)
        offset = (sector[None, :] - sector[:, None]) % sectors
        return ring.to(device), offset.to(device)


class PolarStem(nn.Module):
    """``(M, 3, G, G)`` polar images -> ``(M, C, G / p, G / p)`` ring x sector tokens.

    :meth:`polar` resamples the Cartesian BEV; :meth:`ForestLPR.images` runs it before the
    input layer, on one channel instead of three: the input layer is a per-pixel affine map
    and each polar sample a convex combination of pixels, so the order does not change the
    result (to rounding) and the sampling costs a third.

    The polar image has ``G`` rings (rows) and ``G`` bearings (columns) over the disc of the
    grid's inscribed circle (the corners are dropped, as Scan Context drops them). Each
    bearing averages ``supersample`` bilinear samples: at the outer ring one column spans
    ``2 pi R / G`` (1.6 m for the 60 m grid), wider than a 0.5 m cell, and a stem between two
    samples would otherwise vanish. A ``p x p`` stride-``p`` convolution (the patch
    embedding's) makes the tokens, to which the ring embedding is added.
    """

    def __init__(
        self,
        in_channels: int,
        embed_dim: int,
        image_size: int,
        patch_size: int,
        supersample: int = 4,
    ) -> None:
        super().__init__()
        self.supersample = supersample
        self.proj = nn.Conv2d(in_channels, embed_dim, patch_size, stride=patch_size)
        rings = image_size // patch_size
        self.ring_pos_embed = nn.Parameter(torch.zeros(1, embed_dim, rings, 1))
        nn.init.trunc_normal_(self.ring_pos_embed, std=0.02)
        self.image_size = image_size

    def polar(self, images: torch.Tensor) -> torch.Tensor:
        """``(M, K, G, G)`` -> ``(M, K, G, G)``: rows rings, columns bearings."""
        grid = polar_sampling_grid(self.image_size, self.supersample, images.device)
        grid = grid.to(images.dtype).expand(images.shape[0], -1, -1, -1)
        samples = F.grid_sample(
            images, grid, mode='bilinear', padding_mode='border', align_corners=False
        )
        return F.avg_pool2d(samples, (1, self.supersample)) if self.supersample > 1 else samples

    def forward(self, polar_images: torch.Tensor) -> torch.Tensor:
        return self.proj(polar_images) + self.ring_pos_embed.to(polar_images.dtype)


class CircularAzimuthBias(nn.Module):
    """The attention bias of the polar tokens: ``b[h, (r, s), (r', s')] = A[h, (s' - s) mod
    S] + B[h, r, r']``, zero for pairs with a [class] or [distillation] token. Both tables
    start at zero (attention then sees rings only). ``forward(dtype)`` -> ``(1, H, T, T)``
    with ``T = 2 + R S``, the additive mask of ``scaled_dot_product_attention``."""

    def __init__(self, num_heads: int, rings: int, sectors: int, prefix_tokens: int = 2) -> None:
        super().__init__()
        self.prefix_tokens = prefix_tokens
        self.rings, self.sectors = rings, sectors
        self.azimuth = nn.Parameter(torch.zeros(num_heads, sectors))
        self.ring = nn.Parameter(torch.zeros(num_heads, rings, rings))

    def forward(self, dtype: torch.dtype) -> torch.Tensor:
        ring, offset = circular_token_indices(self.rings, self.sectors, self.azimuth.device)
        patches = self.azimuth[:, offset] + self.ring[:, ring][:, :, ring]
        bias = F.pad(patches, (self.prefix_tokens, 0, self.prefix_tokens, 0))
        return bias[None].to(dtype)


def transform_images(
    images: torch.Tensor, angles: torch.Tensor, shifts: torch.Tensor | None = None
) -> torch.Tensor:
    """Rotate BEV images about their centre by ``angles`` radians, then shift them.

    images (M, C, G, G) float32, angles (M,), shifts (M, 2) in units of half the image
    width (x right, y down) -> (M, C, G, G); bilinear, zeros outside. A rotation of the image
    is a rotation of the submap about z, since the grid is centred on the sensor.
    """
    cos, sin = torch.cos(angles), torch.sin(angles)
    zero = torch.zeros_like(cos)
    tx, ty = (zero, zero) if shifts is None else (shifts[:, 0], shifts[:, 1])
    theta = torch.stack(
        [torch.stack([cos, -sin, tx], dim=1), torch.stack([sin, cos, ty], dim=1)], dim=1
    )
    grid = F.affine_grid(theta, list(images.shape), align_corners=False)
    return F.grid_sample(images, grid, mode='bilinear', padding_mode='zeros', align_corners=False)


def move_images(images: torch.Tensor, dx: float, dy: float) -> torch.Tensor:
    """``images`` (M, C, G, G) moved by ``(dx, dy)`` half image widths (x right, y down),
    zeros coming in, clamped to [0, 1]."""
    count = images.shape[0]
    shift = torch.tensor([[dx, dy]], dtype=images.dtype, device=images.device).expand(count, 2)
    angles = torch.zeros(count, dtype=images.dtype, device=images.device)
    return transform_images(images, angles, shift).clamp(0.0, 1.0)


class ShiftAveraged(nn.Module):
    """A descriptor averaged over translations: the normalised mean of ``model``'s unit
    descriptors of the BEVs moved by each of ``offsets`` (``transform_images`` units); a
    distillation teacher that is less sensitive to where the sensor stood."""

    def __init__(self, model: nn.Module, offsets: list[tuple[float, float]]) -> None:
        super().__init__()
        self.model = model
        self.offsets = [(float(dx), float(dy)) for dx, dy in offsets]

    def forward(self, slices: torch.Tensor) -> torch.Tensor:
        total = 0.0
        for dx, dy in self.offsets:
            moved = slices if (dx, dy) == (0.0, 0.0) else move_images(slices, dx, dy)
            total = total + F.normalize(self.model(moved).float(), dim=-1)
        return F.normalize(total, dim=-1)


class ForestLPR(nn.Module):
    """BEV slices ``(B, S, H, W)`` float32 in [0, 1] -> descriptors ``(B, D)``, unit L2 norm.

    ``num_slices`` is ``S`` (``bev.num_slices``); the ``concat`` variant needs it for its
    input layer, the others check the input against it. Slices are resized bilinearly to
    ``config.image_size`` when ``(H, W)`` differs.
    """

    def __init__(self, config: ModelConfig, num_slices: int) -> None:
        super().__init__()
        if num_slices < 1:
            raise BadConfig(f'num_slices must be >= 1, got {num_slices!r}')
        self.config = config
        self.num_slices = num_slices
        self.variant = config.variant
        self.levels = tuple(config.levels)
        import_timm()
        from timm.models.deit import VisionTransformerDistilled

        in_channels = num_slices if config.variant == 'concat' else 1
        self.input_layer = nn.Conv2d(in_channels, BACKBONE_CHANNELS, kernel_size=1)
        with torch.no_grad():
            for c, (mean, std) in enumerate(zip(IMAGENET_MEAN, IMAGENET_STD)):
                self.input_layer.weight[c].fill_(1.0 / (in_channels * std))
                self.input_layer.bias[c] = -mean / std
        self.backbone = VisionTransformerDistilled(
            img_size=config.image_size,
            patch_size=config.patch_size,
            in_chans=BACKBONE_CHANNELS,
            num_classes=0,
            embed_dim=config.embed_dim,
            depth=config.depth,
            num_heads=config.num_heads,
            mlp_ratio=config.mlp_ratio,
            qkv_bias=True,
        )
        if config.stem == 'conv':
            self.backbone.patch_embed.proj = ConvStem(
                BACKBONE_CHANNELS, config.embed_dim, config.patch_size
            )
        self.azimuth_bias: CircularAzimuthBias | None = None
        if config.stem == 'polar':
            self.backbone.patch_embed.proj = PolarStem(
                BACKBONE_CHANNELS, config.embed_dim, config.image_size, config.patch_size
            )
            # one position vector for every token: where a token is comes from the stem's
            # ring embedding and the attention bias only
            self.backbone.pos_embed = nn.Parameter(torch.zeros(1, 1, config.embed_dim))
            side = config.image_size // config.patch_size
            self.azimuth_bias = CircularAzimuthBias(config.num_heads, side, side)
        token_dim = config.embed_dim * len(self.levels)
        if config.variant in ('paper', 'no_interaction'):
            self.interaction: MultiBevInteraction | None = MultiBevInteraction(
                token_dim, subtract_mean=config.variant == 'paper'
            )
        else:
            self.interaction = None
        self.gem = GeM(config.gem_p)
        # side_tokens() per (BEV size, device): a constant of the configuration
        self._side_tokens: dict[tuple[int, str], torch.Tensor] = {}
        self.projection = nn.Linear(3 * token_dim, config.output_dim, bias=False)  # W_g
        self.ring_pooling: RingPooling | None = None
        if config.pooling == 'rings':
            side = config.image_size // config.patch_size
            self.ring_pooling = RingPooling(token_dim, side, side)
            # from zero: a model initialised from a GeM checkpoint starts as that model
            self.ring_projection = nn.Linear(
                self.ring_pooling.output_dim, config.output_dim, bias=False
            )
            nn.init.zeros_(self.ring_projection.weight)
        if config.ring_spectrum_dim and self.ring_pooling is not None:
            # fitted after training (forestlpr_ros.training.spectrum_head); until then the
            # first ring_spectrum_dim spectrum values
            raw = self.ring_pooling.spectrum_dim(config.ring_spectrum_harmonics)
            self.register_buffer('spectrum_projection', torch.eye(config.ring_spectrum_dim, raw))
            self.register_buffer('spectrum_bias', torch.zeros(config.ring_spectrum_dim))
            if config.ring_spectrum_reduce:
                # fitted with the head; the ring pooling's own reduction until then
                reduce = self.ring_pooling.reduce
                self.register_buffer('spectrum_reduce_weight', reduce.weight.detach().clone())
                self.register_buffer('spectrum_reduce_bias', reduce.bias.detach().clone())
        if config.whitening:
            # fitted after training (forestlpr_ros.training.whitening); identity until then
            self.register_buffer('whitening_mean', torch.zeros(config.output_dim))
            self.register_buffer('whitening_matrix', torch.eye(config.output_dim))
        if config.side_view and config.side_view_dim:
            both = 2 * self.whole_dim
            if config.side_view_dim > both:
                raise BadConfig(
                    f'model.side_view_dim {config.side_view_dim!r} exceeds the {both!r} values '
                    'of the two parts'
                )
            # fitted after training (forestlpr_ros.training.side_view); until then the first
            # side_view_dim values
            self.register_buffer('side_view_projection', torch.eye(config.side_view_dim, both))

    @property
    def whole_dim(self) -> int:
        """The length of the descriptor of one view (the pooled part and the spectra)."""
        return self.config.output_dim + self.spectrum_dim

    @property
    def output_dim(self) -> int:
        if not self.config.side_view:
            return self.whole_dim
        return self.config.side_view_dim or 2 * self.whole_dim

    @property
    def spectrum_dim(self) -> int:
        """The length of the descriptor's ring-spectrum part (0 without one)."""
        if not self.config.ring_spectrum or self.ring_pooling is None:
            return 0
        if self.config.ring_spectrum_dim:
            return self.config.ring_spectrum_dim
        return self.ring_pooling.spectrum_dim(self.config.ring_spectrum_harmonics)

    @property
    def num_patches(self) -> int:
        return self.backbone.patch_embed.num_patches

    def _check_input(self, slices: torch.Tensor) -> None:
        if slices.ndim != 4:
            raise BadConfig(f'slices must have shape (B, S, H, W), got {tuple(slices.shape)!r}')
        expected = self.num_slices
        # 'single' merges any number of slices into one image.
        if self.variant != 'single' and slices.shape[1] != expected:
            raise BadConfig(
                f'model was built for {expected!r} slices, got input {tuple(slices.shape)!r}'
            )

    def images(self, slices: torch.Tensor) -> torch.Tensor:
        """The backbone's input images ``(B * S', 3, image_size, image_size)`` (polar ones for
        the polar stem, see :class:`PolarStem`)."""
        batch, count, height, width = slices.shape
        if self.variant == 'single':
            images = slices if count == 1 else merge_slices(slices)
        elif self.variant == 'concat':
            images = slices
        else:
            images = slices.reshape(batch * count, 1, height, width)
        size = self.config.image_size
        if (height, width) != (size, size):
            images = F.interpolate(images, size=(size, size), mode='bilinear', align_corners=False)
        if self.config.stem == 'polar':
            images = self.backbone.patch_embed.proj.polar(images)
        return self.input_layer(images)

    def tokens(self, images: torch.Tensor) -> torch.Tensor:
        """Multi-level tokens ``P``: images ``(M, 3, h, w)`` -> ``(M, N + 2, L * C)``.

        Rows 0 and 1 are the [class] and [distillation] tokens, then the patches row-major.
        """
        dtype = images.dtype
        images = images.to(self.trunk_dtype)
        outputs = self.backbone.forward_intermediates(
            images,
            attn_mask=self._attention_bias(images),
            indices=[level - 1 for level in self.levels],
            return_prefix_tokens=True,
            norm=True,
            stop_early=True,
            output_fmt='NLC',
            intermediates_only=True,
        )
        tokens = [torch.cat([prefix, patches], dim=1) for patches, prefix in outputs]
        return torch.cat(tokens, -1).to(dtype)

    @property
    def trunk_dtype(self) -> torch.dtype:
        """The transformer's weight dtype: :meth:`tokens` runs it in that dtype and returns
        its tokens in the images' (a bfloat16 trunk under an fp32 head, see
        forestlpr_ros.model.inference)."""
        return next(self.backbone.parameters()).dtype

    def _attention_bias(self, images: torch.Tensor) -> torch.Tensor | None:
        if self.azimuth_bias is None:
            return None
        dtype = images.dtype
        if torch.is_autocast_enabled(images.device.type):
            dtype = torch.get_autocast_dtype(images.device.type)
        return self.azimuth_bias(dtype)

    def fuse(self, tokens: torch.Tensor) -> torch.Tensor:
        """Per-slice tokens ``(B, S, T, F)`` -> fused tokens ``(B, T, F)`` by the variant."""
        if self.interaction is not None:
            return self.interaction(tokens)
        if self.variant == 'maxpool':
            return tokens.amax(dim=1)
        return tokens[:, 0]

    def aggregate(
        self, tokens: torch.Tensor, phases: int = 1, keep: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Fused tokens ``(B, T, F)`` -> ``G`` ``(B, D)`` (paper Eq. 5-6); with ``phases`` P,
        the batch holds P turned copies of B / P submaps, phase-major, whose descriptors are
        averaged before the whitening. ``keep`` ``(B, T - 2)`` 1 / 0: pool only those patch
        tokens, without the [class] and [distillation] tokens (they attended to all)."""
        patches = _kept(tokens[:, 2:], keep)
        prefix = tokens[:, :2] if keep is None else torch.zeros_like(tokens[:, :2])
        global_feature = torch.cat([prefix[:, 0], prefix[:, 1], self.gem(patches)], dim=-1)
        global_feature = F.normalize(global_feature, dim=-1)
        descriptor = self.projection(global_feature)
        if self.ring_pooling is not None:
            rings = F.normalize(self.ring_pooling(tokens[:, 2:], keep), dim=-1)
            descriptor = descriptor + self.ring_projection(rings)
        descriptor = F.normalize(descriptor, dim=-1)
        descriptor = mean_of_copies(descriptor, descriptor.shape[0] // phases)
        if self.config.whitening:
            whitened = (descriptor - self.whitening_mean.to(descriptor.dtype)) @ (
                self.whitening_matrix.to(descriptor.dtype).T
            )
            descriptor = F.normalize(whitened, dim=-1)
        return descriptor

    def forward(self, slices: torch.Tensor) -> torch.Tensor:
        if not self.config.side_view:
            descriptor, fused, batch = self._pooled_and_fused(slices)
            return self._with_spectrum(descriptor, fused, batch)
        if self.config.side_view_tokens:
            descriptor, fused, batch = self._pooled_and_fused(slices)
            whole = self._with_spectrum(descriptor, fused, batch)
            keep = self.side_tokens(slices.shape[-1], slices.device).repeat_interleave(batch, 0)
            pooled = mean_of_copies(self.aggregate(fused, self.config.yaw_phases, keep), batch)
            side = self._with_spectrum(pooled, fused, batch, keep)
            return self._side_view_combined(whole, side)
        mask = side_view_mask(slices.shape[-1], self.config.side_view_blank_deg, slices.device)
        blanked = slices * mask.to(slices.dtype)
        if self.config.side_view_copies:
            descriptor, fused, batch = self._pooled_and_fused(torch.cat([slices, blanked]))
            whole, side = self._with_spectrum(descriptor, fused, batch).chunk(2)
        else:
            whole = self._with_spectrum(*self._pooled_and_fused(slices))
            side = self._with_spectrum(*self._pooled_and_fused(blanked, with_copies=False))
        return self._side_view_combined(whole, side)

    def _side_view_combined(self, whole: torch.Tensor, side: torch.Tensor) -> torch.Tensor:
        weight = self.config.side_view
        both = torch.cat([whole * math.sqrt(1.0 - weight), side * math.sqrt(weight)], dim=-1)
        if not self.config.side_view_dim:
            return both
        return F.normalize(both @ self.side_view_projection.to(both.dtype).T, dim=-1)

    def side_tokens(self, size: int, device: torch.device) -> torch.Tensor:
        """``(Q, N)`` 1 / 0 per copy (heading copies and yaw phases, copy-major, as
        :meth:`_pooled_and_fused` makes them) and patch token: the tokens whose cells lie
        mostly outside the front and rear sectors of ``model.side_view_blank_deg``
        (``model.side_view_tokens``), for a ``size`` x ``size`` BEV. Made once per size and
        device (2 ms on one core, every call otherwise), as a normal tensor even under
        ``inference_mode``."""
        key = (int(size), str(device))
        if key not in self._side_tokens:
            with torch.inference_mode(False), torch.no_grad():
                self._side_tokens[key] = self._side_token_mask(size, device)
        return self._side_tokens[key]

    def _side_token_mask(self, size: int, device: torch.device) -> torch.Tensor:
        mask = side_view_mask(size, self.config.side_view_blank_deg, device)[None, None]
        if self.config.heading_shifts:
            mask = self.heading_copies(mask)
        if self.config.yaw_phases > 1:
            mask = self.turned_phases(mask)
        image = self.config.image_size
        if size != image:
            mask = F.interpolate(mask, size=(image, image), mode='bilinear', align_corners=False)
        if self.config.stem == 'polar':
            mask = self.backbone.patch_embed.proj.polar(mask)
        share = F.avg_pool2d(mask, self.config.patch_size).flatten(1)
        return (share > 0.5).float()

    def forward_with_tokens(self, slices: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The descriptor and the tokens its ring spectra read, ``(B, Q, R * S, F)`` for the
        Q copies of each submap (the spectrum head's fit learns a reduction of them); without
        ``model.side_view`` (see ModelConfig.without_spectrum_head)."""
        if self.config.side_view:
            raise BadConfig('forward_with_tokens describes without model.side_view')
        descriptor, fused, batch = self._pooled_and_fused(slices)
        tokens = fused[:, 2:]
        tokens = tokens.reshape(-1, batch, *tokens.shape[1:]).transpose(0, 1)
        return self._with_spectrum(descriptor, fused, batch), tokens

    def token_spectra(
        self, tokens: torch.Tensor, reduction: tuple[torch.Tensor, torch.Tensor] | None = None
    ) -> torch.Tensor:
        """``(B, Q, R * S, F)`` tokens (:meth:`forward_with_tokens`) -> ``(B, K)`` unit raw
        ring spectra, the mean over the Q copies, as the descriptor's spectrum part reads
        them before its projection (``reduction``: another reduction of the tokens)."""
        copy_major = tokens.transpose(0, 1).reshape(-1, *tokens.shape[2:])
        return self._copies_spectra(copy_major, tokens.shape[0], reduction)

    def _copies_spectra(
        self,
        copy_major: torch.Tensor,
        batch: int,
        reduction: tuple[torch.Tensor, torch.Tensor] | None,
        keep: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """``(Q B, R * S, F)`` copy-major tokens -> ``(B, K)``: the unit raw spectra of every
        heading copy and phase, averaged like the pooled part (``keep``: of those tokens)."""
        harmonics = self.config.ring_spectrum_harmonics
        spectra = self.ring_pooling.spectrum(copy_major, harmonics, reduction, keep)
        return mean_of_copies(spectra, batch)

    def _pooled_and_fused(
        self, slices: torch.Tensor, with_copies: bool = True
    ) -> tuple[torch.Tensor, torch.Tensor, int]:
        """The pooled descriptor ``(B, D0)``, the fused tokens of every copy and B; without
        ``with_copies`` of the slices alone (no heading copies, one yaw phase)."""
        self._check_input(slices)
        if self.config.canonical_yaw:
            angles = canonical_angles(slices, self.config.canonical_yaw).to(slices.dtype)
            slices = transform_images(slices, angles).clamp(0.0, 1.0)
        batch = slices.shape[0]
        if with_copies and self.config.heading_shifts:
            slices = self.heading_copies(slices)
        phases = self.config.yaw_phases if with_copies else 1
        if phases > 1:
            slices = self.turned_phases(slices)
        copies = slices.shape[0]
        tokens = self.tokens(self.images(slices))
        tokens = tokens.reshape(copies, -1, *tokens.shape[1:])
        fused = self.fuse(tokens)
        descriptor = self.aggregate(fused, phases)
        return mean_of_copies(descriptor, batch), fused, batch

    def _with_spectrum(
        self,
        descriptor: torch.Tensor,
        fused: torch.Tensor,
        batch: int,
        keep: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """The pooled descriptor beside the ring spectra of every copy's tokens (with
        ``model.ring_spectrum``; ``keep``: of those tokens), or alone."""
        weight = self.config.ring_spectrum
        if not weight or self.ring_pooling is None:
            return descriptor
        spectrum = self._copies_spectra(fused[:, 2:], batch, self.spectrum_reduction(), keep)
        if self.config.ring_spectrum_dim:
            spectrum = self.project_spectrum(spectrum)
        return torch.cat(
            [descriptor * math.sqrt(1.0 - weight), spectrum * math.sqrt(weight)], dim=-1
        )

    def spectrum_reduction(self) -> tuple[torch.Tensor, torch.Tensor] | None:
        """The head's own (weight, bias) reduction of the tokens for the spectra
        (``model.ring_spectrum_reduce``), or None for the ring pooling's."""
        if not self.config.ring_spectrum_reduce:
            return None
        return self.spectrum_reduce_weight, self.spectrum_reduce_bias

    def project_spectrum(self, spectrum: torch.Tensor) -> torch.Tensor:
        """Unit raw ring spectra ``(B, K)`` -> unit ``(B, ring_spectrum_dim)`` on the learned
        axes: far fewer values for the database to store and search, and axes chosen so that
        places of one forest a few metres apart differ (see training.spectrum_head)."""
        dtype = spectrum.dtype
        projected = spectrum @ self.spectrum_projection.to(dtype).T + self.spectrum_bias.to(dtype)
        return F.normalize(projected, dim=-1)

    def heading_copies(self, slices: torch.Tensor) -> torch.Tensor:
        """``(B, S, G, G)`` -> ``(Q B, S, G, G)``: the slices, then moved by + and - each of
        ``model.heading_shifts`` cells along x (the image rows), copy-major; without the
        unmoved slices when ``model.heading_centre`` is false."""
        half_width = slices.shape[-1] / 2.0
        copies = [slices] if self.config.heading_centre else []
        for cells in self.config.heading_shifts:
            for sign in (1.0, -1.0):
                copies.append(move_images(slices, 0.0, sign * cells / half_width))
        return torch.cat(copies)

    def turned_phases(self, slices: torch.Tensor) -> torch.Tensor:
        """``(B, S, G, G)`` -> ``(P B, S, G, G)``: the slices turned by k / P of a polar
        sector for k = 0 .. P - 1 (``model.yaw_phases`` = P), phase-major."""
        phases = self.config.yaw_phases
        sector = 2.0 * math.pi * self.config.patch_size / self.config.image_size
        copies = [slices]
        for k in range(1, phases):
            angles = torch.full(
                (slices.shape[0],), sector * k / phases, dtype=slices.dtype, device=slices.device
            )
            copies.append(transform_images(slices, angles).clamp(0.0, 1.0))
        return torch.cat(copies)


def mean_of_copies(descriptors: torch.Tensor, batch: int) -> torch.Tensor:
    """``(Q B, D)`` unit rows of Q copy-major copies of B submaps -> ``(B, D)``: the
    normalised sum over the copies (the rows themselves when there is one copy)."""
    if descriptors.shape[0] == batch:
        return descriptors
    summed = descriptors.reshape(-1, batch, descriptors.shape[-1]).sum(dim=0)
    return F.normalize(summed, dim=-1)


def build_model(config: ModelConfig, num_slices: int, seed: int | None = None) -> ForestLPR:
    """A freshly initialised :class:`ForestLPR` (deterministic when ``seed`` is given)."""
    if seed is None:
        return ForestLPR(config, num_slices)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return ForestLPR(config, num_slices)
