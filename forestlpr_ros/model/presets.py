"""Named model configurations: the paper's network and a CPU-sized one.

``paper`` is the network of the paper (DeiT-S: C = 384, 12 layers, 6 heads, patch 16 on the
120 x 120 BEV grid upsampled to 480 x 480, i.e. 30 x 30 = 900 patch tokens of 2 m x 2 m,
levels 2, 7, 12, D = 1024). On the 2-core development machine one submap (5 slices) takes
3.6 s in fp32 and 0.35 s in bf16 (``forestlpr bench model --preset paper``); the paper
reports 16.9 ms on an RTX 3090.

``cpu`` keeps the architecture (DeiT backbone with [class] and [distillation] tokens,
12 layers, multi-level tokens from layers 2, 7, 12, the multi-BEV interaction, GeM
aggregation, two L2 normalisations) and shrinks what costs time, chosen by measuring
``ForestLPR`` at batch 1, 5 slices, 2 threads on that machine (shared with other jobs;
medians of 11-15 runs, bf16 on its AMX units unless marked fp32):

==========================================  =========  =========
C / heads / depth, image, patch (tokens)    fp32 ms    bf16 ms
==========================================  =========  =========
paper: 384 / 6 / 12, 480, patch 16 (900)      3600       348
384 / 6 / 12, 120, patch 10 (144)             148        57-62
384 / 6 / 12, 120, patch 12 (100)             109        40-43
192 / 3 / 12, 120, patch 6 (400)              147        51-58
192 / 3 / 12, 120, patch 8 (225)              75         28-32
**cpu: 192 / 3 / 12, 120, patch 10 (144)**    49-54      24-27
192 / 3 / 6, 120, patch 8 (225)               39         --
==========================================  =========  =========

What ``cpu`` changes and why:

- **Input 120 x 120, the native BEV grid (60 m at 0.5 m).** The paper's 4x bilinear
  upsampling adds tokens, not information; the cost of a ViT grows with the token count.
- **Patch 10 -> 12 x 12 = 144 patches of 5 m x 5 m** (paper: 2 m). Patch 8 (4 m) costs
  1.3-1.4x more per descriptor and 1.7x more per training step (2.5 s vs 1.4 s for
  8 submaps, fp32); the shipped model is trained on the same shared CPU, so the cheaper
  grid wins. Finer grids remain a configuration change (``model.patch_size``).
- **C = 192, 3 heads (DeiT-Ti width)** instead of 384 / 6 (DeiT-S): the only 12-layer
  width that fits the 50 ms budget at 144 tokens with margin for a loaded machine; it is
  also the layout of timm's ``deit_tiny_distilled_patch16_224``, so ImageNet weights can
  initialise it (:mod:`forestlpr_ros.model.timm_init`), as DeiT-S does for ``paper``.
- **Depth 12 and levels 2, 7, 12 kept**: the multi-level tokens are the paper's.
- **D = 512**: the paper compresses 9C = 3456 -> 1024 (3.4x); 9C = 1728 -> 512 keeps that
  ratio and halves the database and the search cost.

The shipped weights are this preset trained, then compressed to 4 of its 12 blocks (1, 2,
7, 12; levels renumbered 2, 3, 4) by :mod:`forestlpr_ros.training.distill` ``--blocks
--mimic`` and run with ``model.heading_shifts`` (three passes of the 4-block network cost
about one of the 12-block one); their configuration is the checkpoint's own.

The ``cpu`` preset needs bf16 (AMX / AVX512-BF16, chosen automatically by
:class:`forestlpr_ros.model.inference.DescriptorExtractor`) for the <= 50 ms target; in
fp32 it takes 49-54 ms on the same machine. A process holding it (Python, torch, timm,
the bf16 weights) has an RSS of about 450 MB, 370 MB of which is importing torch and timm.
"""

from __future__ import annotations

from typing import Literal

from forestlpr_ros.config import ModelConfig
from forestlpr_ros.errors import BadConfig

PresetName = Literal['paper', 'cpu']

PRESETS: dict[str, dict] = {
    'paper': dict(
        image_size=480,
        patch_size=16,
        embed_dim=384,
        depth=12,
        num_heads=6,
        mlp_ratio=4.0,
        levels=(2, 7, 12),
        output_dim=1024,
    ),
    'cpu': dict(
        image_size=120,
        patch_size=10,
        embed_dim=192,
        depth=12,
        num_heads=3,
        mlp_ratio=4.0,
        levels=(2, 7, 12),
        output_dim=512,
    ),
}

# The timm ImageNet checkpoint whose layout (width, heads, tokens) each preset matches.
TIMM_COUNTERPART = {
    'paper': 'deit_small_distilled_patch16_224',
    'cpu': 'deit_tiny_distilled_patch16_224',
}


def model_preset(name: str, **overrides) -> ModelConfig:
    """The :class:`ModelConfig` of preset ``name`` ('paper' or 'cpu'), fields overridable."""
    if name not in PRESETS:
        raise BadConfig(f'unknown model preset {name!r}; known: {sorted(PRESETS)}')
    return ModelConfig(**{**PRESETS[name], **overrides})
