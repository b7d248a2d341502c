"""The ForestLPR network: shapes per variant and preset, hand-computed modules, gradients."""

import dataclasses
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from forestlpr_ros.config import ForestLPRConfig, ModelConfig
from forestlpr_ros.errors import BadConfig
from forestlpr_ros.model.network import (
    GeM,
    MultiBevInteraction,
    build_model,
    merge_slices,
)
from forestlpr_ros.model.presets import model_preset

VARIANTS = ['paper', 'single', 'concat', 'maxpool', 'no_interaction']


def tiny(variant: str = 'paper', **overrides) -> ModelConfig:
    fields = dict(
        variant=variant,
        image_size=32,
        patch_size=8,
        embed_dim=32,
        depth=3,
        num_heads=2,
        levels=(1, 2, 3),
        output_dim=16,
    )
    fields.update(overrides)
    return ModelConfig(**fields)


def bev_batch(batch: int = 2, slices: int = 5, size: int = 40, seed: int = 0) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    occupied = torch.rand(batch, slices, size, size, generator=generator) < 0.1
    return occupied * torch.rand(batch, slices, size, size, generator=generator)


@pytest.mark.parametrize('variant', VARIANTS)
def test_every_variant_gives_unit_descriptors(variant):
    model = build_model(tiny(variant), num_slices=5, seed=0).eval()
    with torch.no_grad():
        out = model(bev_batch())
    assert out.shape == (2, 16) and out.dtype == torch.float32
    assert torch.isfinite(out).all()
    torch.testing.assert_close(out.norm(dim=1), torch.ones(2))
    # Different inputs give different descriptors.
    assert F.cosine_similarity(out[0], out[1], dim=0) < 0.99999


def test_variant_structure():
    assert build_model(tiny('concat'), 5).input_layer.in_channels == 5
    assert build_model(tiny('paper'), 5).input_layer.in_channels == 1
    assert build_model(tiny('paper'), 5).interaction.subtract_mean
    assert not build_model(tiny('no_interaction'), 5).interaction.subtract_mean
    for variant in ('single', 'concat', 'maxpool'):
        assert build_model(tiny(variant), 5).interaction is None


def test_paper_preset_is_deit_small_at_480():
    config = model_preset('paper')
    assert (config.embed_dim, config.depth, config.num_heads) == (384, 12, 6)
    assert (config.image_size, config.patch_size, config.output_dim) == (480, 16, 1024)
    assert config.levels == (2, 7, 12) and config.variant == 'paper'
    model = build_model(config, 5, seed=0)
    assert model.num_patches == 30 * 30
    assert model.backbone.pos_embed.shape == (1, 902, 384)
    assert model.projection.weight.shape == (1024, 9 * 384)
    backbone_params = sum(p.numel() for p in model.backbone.parameters())
    assert 21.5e6 < backbone_params < 22.5e6  # DeiT-S distilled without heads, 900 positions
    # The forward itself at a small image size (480 x 480 takes seconds on a CPU).
    small = build_model(model_preset('paper', image_size=64), 5, seed=0).eval()
    with torch.no_grad():
        out = small(bev_batch(1, 5, 120))
    assert out.shape == (1, 1024)


def test_cpu_preset_forward():
    config = model_preset('cpu')
    assert config.levels == (2, 7, 12) and config.depth == 12
    model = build_model(config, 5, seed=0).eval()
    assert model.num_patches == (120 // config.patch_size) ** 2
    with torch.no_grad():
        out = model(bev_batch(1, 5, 120))
    assert out.shape == (1, config.output_dim)
    with pytest.raises(BadConfig, match='unknown model preset'):
        model_preset('huge')


def test_interaction_matches_hand_computation():
    module = MultiBevInteraction(2)
    with torch.no_grad():
        module.score.weight.copy_(torch.tensor([[1.0, 1.0]]))
    # One token, two slices: P_1 = (1, 0), P_2 = (0, 2). Mean (0.5, 1);
    # dP_1 W_a = 0.5 - 1 = -0.5, dP_2 W_a = -0.5 + 1 = 0.5.
    tokens = torch.tensor([[[[1.0, 0.0]], [[0.0, 2.0]]]])  # (B=1, S=2, T=1, F=2)
    w1 = math.exp(-0.5) / (math.exp(-0.5) + math.exp(0.5))
    weights = module.slice_weights(tokens)
    torch.testing.assert_close(weights, torch.tensor([[[w1], [1 - w1]]]))
    torch.testing.assert_close(module(tokens), torch.tensor([[[w1, 2 * (1 - w1)]]]))
    # The paper's "w/o interaction" (weights from P): P W_a = (1, 2) -> softmax differs
    # from dP W_a only by a constant shift, so the weights are the same.
    plain = MultiBevInteraction(2, subtract_mean=False)
    plain.load_state_dict(module.state_dict())
    torch.testing.assert_close(plain.slice_weights(tokens), weights)


def test_interaction_starts_as_mean_and_is_per_token():
    module = MultiBevInteraction(3)
    tokens = torch.randn(2, 4, 5, 3)
    torch.testing.assert_close(module(tokens), tokens.mean(dim=1))
    with torch.no_grad():
        module.score.weight.normal_()
    weights = module.slice_weights(tokens)
    assert weights.shape == (2, 4, 5)
    torch.testing.assert_close(weights.sum(dim=1), torch.ones(2, 5))
    assert not torch.allclose(weights[:, :, 0], weights[:, :, 1])


def test_gem_matches_hand_computation():
    gem = GeM(p=2.0)
    tokens = torch.tensor([[[1.0], [2.0], [-1.0]]])  # negative -> clamped to eps
    torch.testing.assert_close(gem(tokens), torch.tensor([[math.sqrt(5.0 / 3.0)]]))
    # p = 1 is the mean of positive values; large p approaches the max.
    gem_one = GeM(p=1.0)
    torch.testing.assert_close(gem_one(torch.tensor([[[1.0], [3.0]]])), torch.tensor([[2.0]]))
    assert GeM(p=50.0)(torch.tensor([[[1.0], [3.0]]])).item() == pytest.approx(3.0, rel=0.02)


def test_gem_by_exp_and_log_matches_the_power():
    """The inference paths' exp-log form (GeM.exp_log) gives the trained pow form's pooling
    to float rounding, negative inputs clamped the same way."""
    tokens = torch.randn(3, 144, 64, generator=torch.Generator().manual_seed(0)).abs()
    tokens[0, :5] = -1.0
    gem = GeM(p=2.7)
    expected = gem(tokens)
    gem.exp_log = True
    torch.testing.assert_close(gem(tokens), expected, rtol=1e-5, atol=1e-7)


def test_merge_slices_is_renormalised_max():
    slices = torch.zeros(1, 2, 2, 2)
    slices[0, 0] = torch.tensor([[0.2, 0.4], [0.3, 0.3]])
    slices[0, 1] = torch.tensor([[0.3, 0.1], [0.3, 0.6]])
    # max = [[.3, .4], [.3, .6]], min .3, max .6
    expected = torch.tensor([[[[0.0, 1 / 3], [0.0, 1.0]]]])
    torch.testing.assert_close(merge_slices(slices), expected)


def test_aggregation_follows_equations_5_and_6():
    model = build_model(tiny(), 5, seed=0).eval()
    tokens = torch.randn(2, 6, model.projection.in_features // 3)
    with torch.no_grad():
        model.gem.p.fill_(2.0)
        got = model.aggregate(tokens)
    patches = tokens[:, 2:].clamp(min=1e-6)
    gem = patches.pow(2).mean(dim=1).sqrt()
    g_star = torch.cat([tokens[:, 0], tokens[:, 1], gem], dim=-1)
    g_star = g_star / g_star.norm(dim=-1, keepdim=True)
    g = g_star @ model.projection.weight.T
    torch.testing.assert_close(got, g / g.norm(dim=-1, keepdim=True))


def test_multilevel_tokens_are_normed_block_outputs():
    model = build_model(tiny(levels=(1, 3)), 5, seed=0).eval()
    images = model.images(bev_batch(1))
    with torch.no_grad():
        tokens = model.tokens(images)
        backbone = model.backbone
        x = backbone.patch_embed(images)
        x = backbone._pos_embed(x)
        outputs = []
        for block in backbone.blocks:
            x = block(x)
            outputs.append(backbone.norm(x))
    assert tokens.shape == (5, 2 + 16, 2 * 32)
    torch.testing.assert_close(tokens, torch.cat([outputs[0], outputs[2]], dim=-1))


def test_maxpool_and_paper_fuse_per_slice_tokens():
    maxpool = build_model(tiny('maxpool'), 3, seed=0)
    tokens = torch.randn(1, 3, 4, 96)
    torch.testing.assert_close(maxpool.fuse(tokens), tokens.amax(dim=1))


def test_resizing_is_bilinear():
    model = build_model(tiny(), 5, seed=0).eval()
    big = bev_batch(1, 5, 64)
    resized = F.interpolate(big, size=(32, 32), mode='bilinear', align_corners=False)
    with torch.no_grad():
        torch.testing.assert_close(model(big), model(resized))


def test_wrong_input_shapes_are_rejected():
    model = build_model(tiny(), 5, seed=0)
    with pytest.raises(BadConfig, match='built for 5 slices'):
        model(torch.zeros(1, 4, 32, 32))
    with pytest.raises(BadConfig, match=r'\(B, S, H, W\)'):
        model(torch.zeros(5, 32, 32))
    # 'single' merges any number of slices, including an exact single-band BEV.
    single = build_model(tiny('single'), 5, seed=0).eval()
    with torch.no_grad():
        assert single(torch.rand(1, 1, 32, 32)).shape == (1, 16)


@pytest.mark.parametrize('variant', VARIANTS)
def test_every_parameter_gets_a_gradient(variant):
    model = build_model(tiny(variant), 3, seed=0).train()
    target = torch.randn(2, 16)
    loss = (model(bev_batch(2, 3, 32)) * target).sum()
    loss.backward()
    for name, parameter in model.named_parameters():
        assert parameter.grad is not None, name
        assert torch.isfinite(parameter.grad).all(), name
        assert parameter.grad.abs().sum() > 0, name


def test_eval_is_deterministic_and_seeded_init_is_reproducible():
    first = build_model(tiny(), 5, seed=3).eval()
    second = build_model(tiny(), 5, seed=3).eval()
    third = build_model(tiny(), 5, seed=4).eval()
    batch = bev_batch()
    with torch.no_grad():
        out = first(batch)
        assert torch.equal(out, first(batch))
        assert torch.equal(out, second(batch))
        assert not torch.allclose(out, third(batch))


def test_input_layer_starts_as_imagenet_normalisation():
    model = build_model(tiny(), 5, seed=0)
    image = torch.full((1, 1, 2, 2), 0.5)
    mean = np.array([0.485, 0.456, 0.406])
    std = np.array([0.229, 0.224, 0.225])
    expected = torch.tensor((0.5 - mean) / std, dtype=torch.float32)
    with torch.no_grad():
        torch.testing.assert_close(model.input_layer(image)[0, :, 0, 0], expected)


def test_no_interaction_equals_paper_with_equal_weights():
    # softmax_j(P_j W_a - mean_k P_k W_a) == softmax_j(P_j W_a): the ablation differs only
    # through training, not through the function (see network.py).
    paper = build_model(tiny('paper'), 5, seed=0).eval()
    with torch.no_grad():
        paper.interaction.score.weight.normal_(std=0.5)
    plain = build_model(tiny('no_interaction'), 5, seed=1).eval()
    plain.load_state_dict(paper.state_dict())
    with torch.no_grad():
        torch.testing.assert_close(plain(bev_batch()), paper(bev_batch()), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize('patch_size', [8, 10, 5])
def test_conv_stem_keeps_the_token_grid_and_the_rest_of_the_network(patch_size):
    """stem='conv' replaces only the patch projection: same tokens, levels, aggregation."""
    from forestlpr_ros.model.network import ConvStem

    size = patch_size * 4
    config = tiny(stem='conv', image_size=size, patch_size=patch_size)
    model = build_model(config, 5, seed=0).eval()
    patch = build_model(tiny(image_size=size, patch_size=patch_size), 5, seed=0)
    assert isinstance(model.backbone.patch_embed.proj, ConvStem)
    assert model.num_patches == patch.num_patches == 16
    images = model.images(bev_batch(2, 5, size))
    grid = model.backbone.patch_embed.proj(images)
    assert grid.shape == (10, 32, 4, 4)
    with torch.no_grad():
        out = model(bev_batch(2, 5, size))
    assert out.shape == (2, 16)
    torch.testing.assert_close(out.norm(dim=1), torch.ones(2))
    stem_keys = {k for k in model.state_dict() if 'patch_embed' in k}
    assert stem_keys and all(k.startswith('backbone.patch_embed.proj.layers.') for k in stem_keys)
    others = {k for k in model.state_dict() if 'patch_embed' not in k}
    assert others == {k for k in patch.state_dict() if 'patch_embed' not in k}
    # the stem's output reaches every token, and gradients reach the stem
    model.train()
    model(bev_batch(2, 5, size)).sum().backward()
    assert all(
        p.grad is not None and p.grad.abs().sum() > 0
        for p in model.parameters()
        if p.requires_grad and p.ndim > 1
    )


def test_presets_keep_the_patch_embedding_and_a_wrong_stem_is_refused():
    assert model_preset('paper').stem == 'patch' and model_preset('cpu').stem == 'patch'
    with pytest.raises(BadConfig, match='model.stem'):
        tiny(stem='resnet')


# the polar stem: yaw invariance by construction


@pytest.mark.parametrize('variant', ['paper', 'single'])
def test_polar_stem_descriptor_is_unchanged_by_a_quarter_turn(variant):
    """A 90-degree turn of the BEV is a whole number of sectors: the descriptor is the same,
    where DeiT's patch embedding gives another one."""
    polar = build_model(tiny(variant, stem='polar'), 5, seed=0).eval()  # 4 x 4 tokens
    patch = build_model(tiny(variant), 5, seed=0).eval()
    slices = bev_batch(2, 5, 32)
    turned = torch.rot90(slices, 1, dims=(2, 3))
    with torch.no_grad():
        for model in (polar, patch):  # trained-looking, not the zero initial attention bias
            if model.azimuth_bias is not None:
                model.azimuth_bias.azimuth.normal_(0.0, 1.0)
                model.azimuth_bias.ring.normal_(0.0, 1.0)
        torch.testing.assert_close(polar(turned), polar(slices), rtol=0, atol=2e-5)
        assert (patch(turned) - patch(slices)).abs().max() > 1e-3


def test_ring_pooling_is_unchanged_by_a_quarter_turn_and_starts_as_the_gem_model():
    """The per-ring summaries are cyclic-shift invariant; their projection starts at zero,
    so a model initialised from a GeM checkpoint gives that checkpoint's descriptors."""
    from forestlpr_ros.training.trainer import transfer_weights

    rings = build_model(tiny('single', stem='polar', pooling='rings'), 5, seed=0).eval()
    gem = build_model(tiny('single', stem='polar'), 5, seed=1).eval()
    slices = bev_batch(2, 5, 32)
    with torch.no_grad():
        gem.azimuth_bias.azimuth.normal_(0.0, 1.0)
        transfer_weights(gem, rings)
        torch.testing.assert_close(rings(slices), gem(slices), rtol=0, atol=1e-6)
        rings.ring_projection.weight.normal_(0.0, 1.0)
        moved = rings(slices)
        assert (moved - gem(slices)).abs().max() > 1e-3
        turned = torch.rot90(slices, 1, dims=(2, 3))
        torch.testing.assert_close(rings(turned), moved, rtol=0, atol=2e-5)
    with pytest.raises(BadConfig, match='model.pooling'):
        tiny(pooling='rings')


def test_yaw_phases_average_the_descriptors_of_turns_inside_a_sector():
    """``model.yaw_phases`` P: the descriptor is the normalised sum of the unwhitened
    descriptors of the BEV turned by k / P of a sector (one batch), then whitened; polar
    stem only."""
    import dataclasses
    import math

    from forestlpr_ros.model.network import transform_images
    from forestlpr_ros.training.trainer import transfer_weights

    single = build_model(tiny('single', stem='polar', pooling='rings'), 5, seed=0).eval()
    config = dataclasses.replace(single.config, yaw_phases=2, whitening=True)
    phased = build_model(config, 5, seed=1).eval()
    slices = bev_batch(3, 5, 32)
    with torch.no_grad():
        single.azimuth_bias.azimuth.normal_(0.0, 1.0)
        single.ring_projection.weight.normal_(0.0, 1.0)
        transfer_weights(single, phased)
        mean = torch.randn(16) * 0.1
        matrix = torch.eye(16) + 0.1 * torch.randn(16, 16)
        phased.whitening_mean.copy_(mean)
        phased.whitening_matrix.copy_(matrix)
        half_sector = torch.full((3,), math.pi / 4)  # half of one of 4 sectors
        turned = transform_images(slices, half_sector).clamp(0.0, 1.0)
        both = F.normalize(single(slices) + single(turned), dim=-1)
        expected = F.normalize((both - mean) @ matrix.T, dim=-1)
        torch.testing.assert_close(phased(slices), expected, rtol=0, atol=1e-5)
        assert (phased(slices) - single(slices)).abs().max() > 1e-3
    with pytest.raises(BadConfig, match='yaw_phases'):
        tiny(yaw_phases=2)


def test_canonical_yaw_turns_views_from_any_heading_to_the_same_phase():
    """``model.canonical_yaw`` k: the BEV is turned so that its density's k-th angular
    harmonic has phase zero; a view turned inside a sector then gives nearly the descriptor
    of the unturned one (without it, another descriptor altogether)."""
    import math

    from forestlpr_ros.model.network import canonical_angles, transform_images

    slices = F.avg_pool2d(bev_batch(4, 5, 32), 3, 1, 1) * 5.0  # blobs, not single cells
    angles = canonical_angles(slices, 4)
    assert angles.abs().max() <= math.pi / 4 + 1e-6
    residual = canonical_angles(transform_images(slices, angles), 4)
    assert residual.abs().max() < math.radians(3.0)
    turned = transform_images(slices, torch.full((4,), math.radians(30.0))).clamp(0.0, 1.0)
    cosines = {}
    for order in (0, 4):  # tiny: 4 sectors of 90 degrees, a turn of a third of one
        model = build_model(
            tiny('single', stem='polar', pooling='rings', canonical_yaw=order), 5, seed=0
        )
        model.eval()
        with torch.no_grad():
            model.azimuth_bias.azimuth.normal_(0.0, 1.0)
            model.ring_projection.weight.normal_(0.0, 1.0)
            cosines[order] = (model(slices) * model(turned)).sum(-1)
    assert cosines[4].min() > 0.9 and cosines[0].max() < 0.9
    with pytest.raises(BadConfig, match='canonical_yaw'):
        tiny('single', stem='polar', canonical_yaw=3)
    with pytest.raises(BadConfig, match='canonical_yaw'):
        tiny('single', canonical_yaw=4)


def test_heading_shifts_average_the_whitened_descriptors_of_moved_copies():
    """``model.heading_shifts`` (cells): the mean of the whitened unit descriptors of the BEV
    and of its copies moved by +- each value along the rows (the sensor's x axis), with the
    yaw phases averaged inside each copy first; ``heading_centre`` false leaves the BEV out."""
    from forestlpr_ros.model.network import transform_images
    from forestlpr_ros.training.trainer import transfer_weights

    slices = F.avg_pool2d(bev_batch(3, 5, 32), 3, 1, 1) * 5.0
    common = dict(stem='polar', pooling='rings', whitening=True, yaw_phases=2)
    plain = build_model(tiny('single', **common), 5, seed=0)
    shifted = build_model(tiny('single', heading_shifts=(2.0, 3.5), **common), 5, seed=1)
    spread_config = tiny('single', heading_shifts=(2.0, 3.5), heading_centre=False, **common)
    spread = build_model(spread_config, 5, seed=2)
    plain.eval()
    shifted.eval()
    spread.eval()
    with torch.no_grad():
        plain.azimuth_bias.azimuth.normal_(0.0, 1.0)
        plain.whitening_matrix.add_(0.1 * torch.randn(16, 16))
        transfer_weights(plain, shifted)
        transfer_weights(plain, spread)
        moved_total = torch.zeros(3, 16)
        for cells in (2.0, 3.5):
            for sign in (1.0, -1.0):
                move = torch.zeros(3, 2)
                move[:, 1] = sign * cells / 16.0
                moved = transform_images(slices, torch.zeros(3), move).clamp(0.0, 1.0)
                moved_total = moved_total + plain(moved)
        expected = F.normalize(plain(slices) + moved_total, dim=-1)
        torch.testing.assert_close(shifted(slices), expected, rtol=0, atol=1e-5)
        assert (shifted(slices) - plain(slices)).abs().max() > 1e-3
        # heading_centre false: the moved copies only
        expected = F.normalize(moved_total, dim=-1)
        torch.testing.assert_close(spread(slices), expected, rtol=0, atol=1e-5)
        assert (spread(slices) - shifted(slices)).abs().max() > 1e-3
    for bad in ((0.0,), (-1.0,), (65.0,)):
        with pytest.raises(BadConfig, match='heading_shifts'):
            tiny(heading_shifts=bad)
    with pytest.raises(BadConfig, match='heading_centre'):
        tiny(heading_centre=False)


def test_ring_spectrum_sits_beside_the_pooled_descriptor_and_ignores_whole_sectors():
    """``model.ring_spectrum`` w: the descriptor is the pooled one times sqrt(1 - w) beside
    the unit ring spectra of the tokens times sqrt(w), both averaged over the heading copies;
    D grows by rings x (harmonics + 1) x the reduced channels; the same weights give the
    pooled part unchanged; a quarter turn (whole sectors) changes nothing."""
    from forestlpr_ros.model.checkpoint import descriptor_identity
    from forestlpr_ros.training.trainer import transfer_weights

    common = dict(stem='polar', pooling='rings', heading_shifts=(2.0,))
    plain = build_model(tiny('single', **common), 5, seed=0).eval()
    spectral_config = tiny('single', ring_spectrum=0.6, ring_spectrum_harmonics=2, **common)
    spectral = build_model(spectral_config, 5, seed=1).eval()
    slices = F.avg_pool2d(bev_batch(3, 5, 32), 3, 1, 1) * 5.0
    with torch.no_grad():
        plain.azimuth_bias.azimuth.normal_(0.0, 1.0)
        plain.ring_projection.weight.normal_(0.0, 1.0)
        transfer_weights(plain, spectral)
        out = spectral(slices)
        reduced = plain.ring_pooling.reduce.out_features
        assert spectral.output_dim == 16 + 4 * 3 * reduced == out.shape[1]
        torch.testing.assert_close(out.norm(dim=-1), torch.ones(3), rtol=0, atol=1e-5)
        torch.testing.assert_close(out[:, :16], plain(slices) * math.sqrt(0.4), rtol=0, atol=1e-6)
        spectra = out[:, 16:] / math.sqrt(0.6)
        torch.testing.assert_close(spectra.norm(dim=-1), torch.ones(3), rtol=0, atol=1e-5)
        # without the heading copies (which move along the sensor's own x axis), a quarter
        # turn is a whole number of sectors
        still_config = tiny(
            'single', stem='polar', pooling='rings', ring_spectrum=0.6, ring_spectrum_harmonics=2
        )
        still = build_model(still_config, 5, seed=2).eval()
        transfer_weights(plain, still)
        turned = torch.rot90(slices, 1, dims=(2, 3))
        torch.testing.assert_close(still(turned), still(slices), rtol=0, atol=2e-5)
    # off, it leaves the descriptor identity of earlier databases alone
    assert descriptor_identity(ForestLPRConfig()) == descriptor_identity(
        ForestLPRConfig(model=ModelConfig(ring_spectrum=0.0))
    )
    with pytest.raises(BadConfig, match='ring_spectrum'):
        tiny('single', stem='polar', ring_spectrum=0.5)
    with pytest.raises(BadConfig, match='ring_spectrum_harmonics'):
        tiny('single', ring_spectrum=0.5, ring_spectrum_harmonics=3, **common)


def test_ring_spectrum_head_projects_the_spectra_as_the_fit_computes_them():
    """``model.ring_spectrum_dim`` P: the spectrum part is the unit projection of the raw
    spectra on the head's P axes (plus its bias), D = output_dim + P; the fitting tool's
    ``combined`` of the describing model's [pooled, raw spectra] gives the same descriptor;
    a turn by whole sectors still changes nothing; the head needs the spectra on."""
    from forestlpr_ros.training.spectrum_head import combined, describing_config
    from forestlpr_ros.training.trainer import rebuilt

    common = dict(stem='polar', pooling='rings', ring_spectrum=0.7, ring_spectrum_harmonics=2)
    headed = build_model(tiny('single', ring_spectrum_dim=6, **common), 5, seed=0).eval()
    raw_dim = headed.ring_pooling.spectrum_dim(2)
    with torch.no_grad():
        headed.azimuth_bias.azimuth.normal_(0.0, 1.0)
        headed.spectrum_projection.normal_(0.0, 1.0)
        headed.spectrum_bias.normal_(0.0, 0.1)
    assert headed.spectrum_projection.shape == (6, raw_dim)
    slices = F.avg_pool2d(bev_batch(3, 5, 32), 3, 1, 1) * 5.0
    describing = rebuilt(headed, describing_config(headed.config), 5).eval()
    with torch.no_grad():
        out = headed(slices)
        assert headed.output_dim == 16 + 6 == out.shape[1]
        torch.testing.assert_close(out.norm(dim=-1), torch.ones(3), rtol=0, atol=1e-5)
        parts = describing(slices) * math.sqrt(2.0)
        assert parts.shape[1] == 16 + raw_dim
        expected = combined(
            parts[:, :16], parts[:, 16:], headed.spectrum_projection, headed.spectrum_bias, 0.7
        )
        torch.testing.assert_close(out, expected, rtol=0, atol=1e-5)
        turned = torch.rot90(slices, 1, dims=(2, 3))
        torch.testing.assert_close(headed(turned), out, rtol=0, atol=2e-5)
    with pytest.raises(BadConfig, match='ring_spectrum_dim'):
        tiny('single', stem='polar', pooling='rings', ring_spectrum_dim=6)


def test_the_heads_own_token_reduction_reads_the_tokens_the_fit_keeps():
    """``model.ring_spectrum_reduce``: the spectra read the tokens through the head's own
    reduction, a copy of the ring pooling's until fitted (the same descriptor then); the
    tokens of ``forward_with_tokens`` through ``token_spectra`` are the spectra the
    descriptor projects, with any reduction; a turn by whole sectors still changes nothing;
    the option needs the head."""
    from forestlpr_ros.training.spectrum_head import combined

    common = dict(
        stem='polar', pooling='rings', ring_spectrum=0.7, ring_spectrum_harmonics=2,
        ring_spectrum_dim=6,
    )  # fmt: skip
    plain = build_model(tiny('single', **common), 5, seed=0).eval()
    own = build_model(tiny('single', ring_spectrum_reduce=True, **common), 5, seed=0).eval()
    slices = F.avg_pool2d(bev_batch(3, 5, 32), 3, 1, 1) * 5.0
    with torch.no_grad():
        torch.testing.assert_close(own(slices), plain(slices), rtol=0, atol=1e-6)
        own.spectrum_reduce_weight.normal_(0.0, 0.2)
        own.spectrum_reduce_bias.normal_(0.0, 0.1)
        out, tokens = own.forward_with_tokens(slices)
        torch.testing.assert_close(out, own(slices), rtol=0, atol=1e-6)
        assert tokens.shape[:2] == (3, 1) and tokens.shape[2] == 4 * 4
        assert (out - plain(slices)).abs().max() > 1e-3
        spectra = own.token_spectra(tokens, own.spectrum_reduction())
        pooled = out[:, :16] / math.sqrt(0.3)
        expected = combined(pooled, spectra, own.spectrum_projection, own.spectrum_bias, 0.7)
        torch.testing.assert_close(out, expected, rtol=0, atol=1e-5)
        turned = torch.rot90(slices, 1, dims=(2, 3))
        torch.testing.assert_close(own(turned), out, rtol=0, atol=2e-5)
    with pytest.raises(BadConfig, match='ring_spectrum_reduce'):
        tiny('single', stem='polar', pooling='rings', ring_spectrum=0.7, ring_spectrum_reduce=True)


def test_side_view_mask_blanks_the_front_and_the_rear_sector():
    """The grid's rows run from the front edge to the rear one: the mask is 0 straight ahead
    and behind, 1 to the left and right, and blanks 2 x the width of the circle."""
    from forestlpr_ros.model.network import side_view_mask

    mask = side_view_mask(60, 120.0, torch.device('cpu'))
    assert mask[0, 30] == 0 and mask[59, 29] == 0  # front and rear edges, middle column
    assert mask[30, 0] == 1 and mask[29, 59] == 1  # left and right edges, middle row
    centre = torch.arange(60, dtype=torch.float64) - 29.5
    inside = torch.hypot(*torch.meshgrid(centre, centre, indexing='ij')) < 30
    blanked = float(1.0 - mask[inside].mean())
    assert abs(blanked - 240.0 / 360.0) < 0.02
    narrow = side_view_mask(60, 60.0, torch.device('cpu'))
    assert abs(float(1.0 - narrow[inside].mean()) - 120.0 / 360.0) < 0.02


def test_side_view_sits_beside_the_whole_descriptor_and_reads_the_sides_only():
    """``model.side_view`` v: the descriptor of the whole BEV times sqrt(1 - v) beside that of
    the BEV with its front and rear sectors blanked times sqrt(v), from the same weights;
    content straight ahead or behind moves only the first part; D doubles; the fits'
    describing configuration has it off; off, earlier databases keep their identity."""
    from forestlpr_ros.model.checkpoint import descriptor_identity
    from forestlpr_ros.model.network import side_view_mask
    from forestlpr_ros.training.trainer import transfer_weights

    common = dict(
        stem='polar',
        pooling='rings',
        heading_shifts=(2.0,),
        ring_spectrum=0.5,
        ring_spectrum_harmonics=2,
    )
    plain = build_model(tiny('single', **common), 5, seed=0).eval()
    sided = build_model(tiny('single', side_view=0.3, side_view_blank_deg=90.0, **common), 5)
    sided.eval()
    slices = F.avg_pool2d(bev_batch(3, 5, 32), 3, 1, 1) * 5.0
    mask = side_view_mask(32, 90.0, torch.device('cpu'))
    with torch.no_grad():
        plain.ring_projection.weight.normal_(0.0, 1.0)
        transfer_weights(plain, sided)
        out = sided(slices)
        assert sided.output_dim == 2 * plain.output_dim == out.shape[1]
        torch.testing.assert_close(out.norm(dim=-1), torch.ones(3), rtol=0, atol=1e-5)
        whole, side = out[:, : plain.output_dim], out[:, plain.output_dim :]
        torch.testing.assert_close(whole, plain(slices) * math.sqrt(0.7), rtol=0, atol=1e-6)
        torch.testing.assert_close(side, plain(slices * mask) * math.sqrt(0.3), rtol=0, atol=1e-6)
        assert float((plain(slices) * plain(slices * mask)).sum(-1).max()) < 0.999
        ahead = slices.clone()
        ahead[:, :, :4, 14:18] = 1.0  # a stem straight ahead, inside the blanked front sector
        moved = sided(ahead)
        assert float((moved[:, : plain.output_dim] - whole).abs().max()) > 1e-3
        torch.testing.assert_close(moved[:, plain.output_dim :], side, rtol=0, atol=1e-6)
        with pytest.raises(BadConfig, match='side_view'):
            sided.forward_with_tokens(slices)
        # in one pass: the side part is the descriptor of the blanked BEV without the
        # heading copies, the whole part as before
        one_pass_config = dataclasses.replace(sided.config, side_view_copies=False)
        one_pass = build_model(one_pass_config, 5).eval()
        single_config = dataclasses.replace(plain.config, heading_shifts=())
        single = build_model(single_config, 5).eval()
        transfer_weights(plain, one_pass)
        transfer_weights(plain, single)
        quick = one_pass(slices)
        torch.testing.assert_close(quick[:, : plain.output_dim], whole, rtol=0, atol=1e-6)
        expected = single(slices * mask) * math.sqrt(0.3)
        torch.testing.assert_close(quick[:, plain.output_dim :], expected, rtol=0, atol=1e-6)
        assert float((quick[:, plain.output_dim :] - side).abs().max()) > 1e-3
    assert sided.config.without_spectrum_head().side_view == 0.0
    assert descriptor_identity(ForestLPRConfig()) == descriptor_identity(
        ForestLPRConfig(model=ModelConfig(side_view=0.0))
    )
    for bad in (dict(side_view=1.0), dict(side_view=-0.1), dict(side_view_blank_deg=180.0)):
        with pytest.raises(BadConfig, match='side_view'):
            tiny('single', **bad)


def test_side_view_from_the_tokens_keeps_the_side_sectors_at_no_extra_pass():
    """``model.side_view_tokens``: the side part pools the whole view's own tokens of the side
    sectors (12 sectors of 30 degrees: the two either side of left and of right for 120
    degrees blanked front and rear), so the network runs no more passes; the whole part is
    the plain model's; a turn by 180 degrees changes neither part, one by 90 degrees (which
    the whole part does not see) changes the side part; the pooling ignores the dropped
    tokens whatever they hold."""
    from forestlpr_ros.training.trainer import transfer_weights

    common = dict(
        stem='polar',
        pooling='rings',
        image_size=48,
        patch_size=4,
        depth=2,
        levels=(1, 2),
        ring_spectrum=0.5,
        ring_spectrum_harmonics=2,
    )
    plain = build_model(tiny('single', **common), 5, seed=0).eval()
    sided = build_model(tiny('single', side_view=0.4, side_view_tokens=True, **common), 5).eval()
    slices = F.avg_pool2d(bev_batch(2, 5, 48), 3, 1, 1) * 5.0
    images = []
    sided.backbone.patch_embed.register_forward_pre_hook(lambda _, x: images.append(len(x[0])))
    with torch.no_grad():
        plain.ring_projection.weight.normal_(0.0, 1.0)
        transfer_weights(plain, sided)
        keep = sided.side_tokens(48, torch.device('cpu'))
        assert keep.shape == (1, 12 * 12)
        kept_sectors = keep.reshape(12, 12)[3:].bool().all(dim=0)
        assert kept_sectors.nonzero().flatten().tolist() == [0, 5, 6, 11]
        assert not keep.reshape(12, 12)[:, [1, 2, 3, 4, 7, 8, 9, 10]].any()
        out = sided(slices)
        assert images == [2] and sided.output_dim == 2 * plain.output_dim == out.shape[1]
        whole, side = out[:, : plain.output_dim], out[:, plain.output_dim :]
        torch.testing.assert_close(whole, plain(slices) * math.sqrt(0.6), rtol=0, atol=1e-6)
        assert float((whole * side).sum(-1).max()) / math.sqrt(0.24) < 0.999
        half_turn = sided(torch.rot90(slices, 2, dims=(2, 3)))
        torch.testing.assert_close(half_turn, out, rtol=0, atol=2e-5)
        quarter = sided(torch.rot90(slices, 1, dims=(2, 3)))
        torch.testing.assert_close(quarter[:, : plain.output_dim], whole, rtol=0, atol=2e-5)
        assert float((quarter[:, plain.output_dim :] - side).abs().max()) > 1e-3
        # the pooling reads the kept tokens only
        fused = sided.fuse(sided.tokens(sided.images(slices)).reshape(2, 1, -1, 32 * 2))
        noise = torch.randn_like(fused) * (1.0 - torch.cat([torch.ones(1, 2), keep], 1))[..., None]
        keeps = keep.expand(2, -1)
        torch.testing.assert_close(
            sided.aggregate(fused + noise, 1, keeps), sided.aggregate(fused, 1, keeps)
        )
        ring_pooling = sided.ring_pooling
        torch.testing.assert_close(
            ring_pooling.spectrum((fused + noise)[:, 2:], 2, None, keeps),
            ring_pooling.spectrum(fused[:, 2:], 2, None, keeps),
        )
        shifted = build_model(
            dataclasses.replace(sided.config, heading_shifts=(2.0,), yaw_phases=2), 5
        )
        assert shifted.side_tokens(48, torch.device('cpu')).shape == (6, 12 * 12)
    for bad in (dict(side_view_copies=False), dict(canonical_yaw=4)):
        with pytest.raises(BadConfig, match='side_view_tokens'):
            tiny('single', side_view=0.4, side_view_tokens=True, **common, **bad)


def test_polar_image_rows_are_rings_and_a_turn_shifts_its_columns():
    from forestlpr_ros.model.network import PolarStem

    stem = PolarStem(1, 8, image_size=40, patch_size=8)
    image = torch.zeros(1, 1, 40, 40)
    image[0, 0, 20, 38] = 1.0  # one cell 18.5 cells right of the centre: the outer ring
    polar = stem.polar(image)[0, 0]
    rings = polar.sum(dim=1)
    assert polar.shape == (40, 40) and rings.argmax() in (36, 37)  # radius 18.5 / 20
    assert rings[:34].abs().max() < 1e-6  # the cell shows up on its own ring only
    turned = stem.polar(torch.rot90(image, 1, dims=(2, 3)))[0, 0]
    shift = int(torch.argmax(turned.sum(0))) - int(torch.argmax(polar.sum(0)))
    assert shift % 10 == 0 and shift % 40 != 0  # a quarter of the 40 bearings
    torch.testing.assert_close(turned, torch.roll(polar, shift, dims=1), rtol=0, atol=1e-6)


@pytest.mark.parametrize('variant', ['paper', 'concat'])
def test_polar_images_are_sampled_before_the_input_layer_as_if_after_it(variant):
    """The input layer is a per-pixel affine map and a polar sample a convex combination of
    pixels: sampling the BEV first (one channel, a third of the work) gives the images of
    sampling the input layer's three channels."""
    model = build_model(tiny(variant, stem='polar'), num_slices=5, seed=0).eval()
    with torch.no_grad():
        model.input_layer.weight.normal_(0.0, 1.0)
        model.input_layer.bias.normal_(0.0, 1.0)
        slices = bev_batch(2, 5, 32)
        images = model.images(slices)
        flat = slices if variant == 'concat' else slices.reshape(10, 1, 32, 32)
        after = model.backbone.patch_embed.proj.polar(model.input_layer(flat))
    assert images.shape == after.shape == (len(flat), 3, 32, 32)
    torch.testing.assert_close(images, after, rtol=0, atol=1e-5)


def test_polar_stem_samples_every_cell_of_the_outer_ring():
    """Averaging several samples per bearing: no cell falls between two columns."""
    from forestlpr_ros.model.network import PolarStem

    stem = PolarStem(1, 8, image_size=120, patch_size=10)
    centre = 59.5
    for degrees in range(0, 360, 7):
        image = torch.zeros(1, 1, 120, 120)
        x = int(round(centre + 28.0 * math.cos(math.radians(degrees))))
        y = int(round(centre + 28.0 * math.sin(math.radians(degrees))))
        image[0, 0, y, x] = 1.0
        assert stem.polar(image).sum() > 0.1, degrees


def test_circular_azimuth_bias_depends_on_rings_and_sector_offset_only():
    from forestlpr_ros.model.network import CircularAzimuthBias

    bias_module = CircularAzimuthBias(num_heads=2, rings=3, sectors=4)
    with torch.no_grad():
        bias_module.azimuth.normal_()
        bias_module.ring.normal_()
    bias = bias_module(torch.float32)[0]
    assert bias.shape == (2, 2 + 12, 2 + 12)
    assert bias[:, :2].abs().max() == 0 and bias[:, :, :2].abs().max() == 0

    def token(r, s):
        return 2 + r * 4 + s % 4

    for r, s, r2, s2 in [(0, 0, 1, 3), (2, 1, 0, 2), (1, 3, 1, 0)]:
        for turn in range(4):
            torch.testing.assert_close(
                bias[:, token(r, s + turn), token(r2, s2 + turn)],
                bias[:, token(r, s), token(r2, s2)],
            )
    assert not torch.allclose(bias[:, token(0, 0), token(0, 1)], bias[:, token(0, 0), token(0, 2)])


def test_polar_stem_trains_every_parameter_and_survives_bf16_autocast():
    model = build_model(tiny(stem='polar', image_size=48), 5, seed=0)
    assert model.backbone.pos_embed.shape == (1, 1, 32)  # no position of its own per token
    model(bev_batch(2, 5, 48)).sum().backward()
    for name in ('backbone.patch_embed.proj.ring_pos_embed', 'azimuth_bias.azimuth'):
        grad = dict(model.named_parameters())[name].grad
        assert grad is not None and grad.abs().sum() > 0, name
    with torch.no_grad(), torch.autocast('cpu', dtype=torch.bfloat16):
        out = model.eval()(bev_batch(2, 5, 48))
    assert torch.isfinite(out).all()


def test_whitening_is_the_identity_until_fitted_and_then_whitens_the_descriptor():
    from forestlpr_ros.training.trainer import transfer_weights

    plain = build_model(tiny('single', stem='polar'), 5, seed=0).eval()
    whitened = build_model(tiny('single', stem='polar', whitening=True), 5, seed=1).eval()
    transfer_weights(plain, whitened)
    slices = bev_batch(3, 5, 32)
    with torch.no_grad():
        torch.testing.assert_close(whitened(slices), plain(slices), rtol=0, atol=1e-6)
        mean, matrix = torch.randn(16) * 0.1, torch.randn(16, 16)
        whitened.whitening_mean.copy_(mean)
        whitened.whitening_matrix.copy_(matrix)
        expected = torch.nn.functional.normalize((plain(slices) - mean) @ matrix.T, dim=-1)
        torch.testing.assert_close(whitened(slices), expected, rtol=0, atol=1e-5)
    assert 'whitening_matrix' in whitened.state_dict()  # saved with the weights


def test_the_head_made_parameters_trains_with_the_network_and_saves_as_before(tmp_path):
    """``training.train_head``: the head's buffers become parameters under the same names,
    so the descriptor, the state dict and a saved checkpoint are unchanged, and a loss's
    gradient now reaches the head."""
    from forestlpr_ros.model.checkpoint import load_checkpoint, save_checkpoint
    from forestlpr_ros.model.network import HEAD_TENSORS
    from forestlpr_ros.training.trainer import head_as_parameters

    common = dict(
        stem='polar', pooling='rings', ring_spectrum=0.7, ring_spectrum_harmonics=2,
        ring_spectrum_dim=6, ring_spectrum_reduce=True,
    )  # fmt: skip
    fixed = build_model(tiny('single', **common), 5, seed=0).eval()
    trained = build_model(tiny('single', **common), 5, seed=0).eval()
    slices = F.avg_pool2d(bev_batch(2, 5, 32), 3, 1, 1) * 5.0
    assert head_as_parameters(trained) == list(HEAD_TENSORS)
    assert set(HEAD_TENSORS) <= dict(trained.named_parameters()).keys()
    assert not set(HEAD_TENSORS) & dict(fixed.named_parameters()).keys()
    assert trained.state_dict().keys() == fixed.state_dict().keys()
    with torch.no_grad():
        torch.testing.assert_close(trained(slices), fixed(slices), rtol=0, atol=0)
    trained(slices)[:, -6:].sum().backward()
    assert trained.spectrum_projection.grad is not None
    assert trained.spectrum_projection.grad.abs().max() > 0
    config = ForestLPRConfig(model=tiny('single', **common))
    config = dataclasses.replace(config, bev=dataclasses.replace(config.bev, num_slices=5))
    save_checkpoint(tmp_path / 'trained.pt', trained, config)
    loaded = load_checkpoint(tmp_path / 'trained.pt').model.eval()
    with torch.no_grad():
        torch.testing.assert_close(loaded(slices), fixed(slices), rtol=0, atol=0)
