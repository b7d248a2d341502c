"""The side view's projection (forestlpr_ros.training.side_view) and its place in the model."""

import dataclasses
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from forestlpr_ros.errors import BadConfig, BadDataset
from forestlpr_ros.training.side_view import fit_projection


def test_the_projection_keeps_the_inner_products_of_rows_in_few_directions():
    """Unit rows that lie near a 6-dimensional subspace of 40: six orthonormal axes keep
    nearly all of them and their inner products; fewer keep less; too many are refused."""
    rng = np.random.default_rng(0)
    basis = np.linalg.qr(rng.normal(size=(40, 6)))[0].T
    rows = rng.normal(size=(300, 6)) @ basis + 1e-3 * rng.normal(size=(300, 40))
    rows /= np.linalg.norm(rows, axis=1, keepdims=True)
    axes, kept = fit_projection(rows, 6)
    assert axes.shape == (6, 40) and kept > 0.999
    np.testing.assert_allclose(axes @ axes.T, np.eye(6), atol=1e-5)
    projected = rows @ axes.T
    np.testing.assert_allclose(projected @ projected.T, rows @ rows.T, atol=5e-3)
    assert fit_projection(rows, 3)[1] < 0.9
    with pytest.raises(BadDataset, match='exceeds'):
        fit_projection(rows, 41)
    with pytest.raises(BadDataset, match='cannot fit'):
        fit_projection(rows[:4], 6)


def test_the_projected_side_view_is_the_unit_projection_of_the_two_parts():
    """``model.side_view_dim`` k: the two parts' descriptor projected on k axes, unit; the
    first k values until fitted; more axes than values, or a dim without the side view,
    refused."""
    from test_model import bev_batch, tiny

    from forestlpr_ros.model.network import build_model
    from forestlpr_ros.training.trainer import transfer_weights

    common = dict(stem='polar', pooling='rings', side_view=0.5, side_view_blank_deg=90.0)
    both = build_model(tiny('single', **common), 5, seed=0).eval()
    projected = build_model(tiny('single', side_view_dim=12, **common), 5).eval()
    assert both.output_dim == 32 and projected.output_dim == 12
    transfer_weights(both, projected)
    slices = F.avg_pool2d(bev_batch(3, 5, 32), 3, 1, 1) * 5.0
    axes = torch.linalg.qr(torch.randn(32, 12))[0].T
    with torch.no_grad():
        full = both(slices)
        torch.testing.assert_close(projected(slices), F.normalize(full[:, :12], dim=-1))
        projected.side_view_projection.copy_(axes)
        out = projected(slices)
    torch.testing.assert_close(out, F.normalize(full @ axes.T, dim=-1), rtol=0, atol=1e-6)
    assert math.isclose(float(out.norm(dim=-1).min()), 1.0, rel_tol=1e-5)
    with pytest.raises(BadConfig, match='exceeds'):
        build_model(tiny('single', side_view_dim=33, **common), 5)
    with pytest.raises(BadConfig, match='side_view_dim'):
        tiny('single', stem='polar', pooling='rings', side_view_dim=12)


@pytest.mark.slow
def test_the_command_fits_the_projection_into_a_checkpoint(tmp_path, capsys):
    """``python -m forestlpr_ros.training.side_view`` on two small simulated worlds: the
    result has the side view on, its projection fitted (orthonormal rows, not the initial
    ones) onto the descriptor size without the side view, the same network weights, and the
    fit in its metadata."""
    import json

    from test_spectrum_head import cloud_worlds
    from test_training import TINY_MODEL

    from forestlpr_ros.config import ForestLPRConfig, with_overrides
    from forestlpr_ros.model.checkpoint import load_checkpoint, save_checkpoint
    from forestlpr_ros.model.network import build_model
    from forestlpr_ros.training.side_view import main

    roots = cloud_worlds(tmp_path)
    model_config = dataclasses.replace(TINY_MODEL, stem='polar', pooling='rings')
    config = with_overrides(
        ForestLPRConfig(model=model_config), {'preprocess.csf.cloth_resolution': 1.0}
    )
    source = tmp_path / 'source.pt'
    save_checkpoint(source, build_model(config.model, 5, seed=3), config)
    out = tmp_path / 'sided.pt'
    code = main(['--checkpoint', str(source), '--dataset', roots[0], '--dataset', roots[1],
                 '--cache-dir', str(tmp_path / 'cache'), '--out', str(out), '--json'])  # fmt: skip
    captured = capsys.readouterr()
    assert code == 0, captured.err
    fitted = json.loads(captured.out)
    assert fitted['worlds'] == 2 and fitted['submaps'] == 24
    assert fitted['dim'] == TINY_MODEL.output_dim and 0.5 < fitted['kept'] <= 1.0 + 1e-9
    sided = load_checkpoint(out)
    model = sided.config.model
    assert (model.side_view, model.side_view_blank_deg, model.side_view_dim) == (0.5, 120.0, 16)
    axes = sided.model.side_view_projection
    torch.testing.assert_close(axes @ axes.T, torch.eye(16), rtol=0, atol=1e-5)
    assert not torch.equal(axes, torch.eye(16, 32))
    assert sided.metadata['side_view']['source_digest'] == load_checkpoint(source).weights_digest
    with torch.no_grad():
        assert sided.model(torch.rand(2, 5, 40, 40)).shape == (2, 16)
    quick = tmp_path / 'quick.pt'
    code = main(['--checkpoint', str(source), '--dataset', roots[0], '--dataset', roots[1],
                 '--cache-dir', str(tmp_path / 'cache'), '--out', str(quick), '--one-pass',
                 '--weight', '0.3', '--json'])  # fmt: skip
    assert code == 0 and json.loads(capsys.readouterr().out)['copies'] is False
    quick_model = load_checkpoint(quick).config.model
    assert (quick_model.side_view, quick_model.side_view_copies) == (0.3, False)
    pooled = tmp_path / 'pooled.pt'
    code = main(['--checkpoint', str(source), '--dataset', roots[0], '--dataset', roots[1],
                 '--cache-dir', str(tmp_path / 'cache'), '--out', str(pooled), '--tokens',
                 '--weight', '0.35', '--json'])  # fmt: skip
    assert code == 0 and json.loads(capsys.readouterr().out)['tokens'] is True
    tokens = load_checkpoint(pooled)
    assert (tokens.config.model.side_view, tokens.config.model.side_view_tokens) == (0.35, True)
    with torch.no_grad():
        assert tokens.model(torch.rand(2, 5, 40, 40)).shape == (2, 16)
    both = ['--tokens', '--one-pass']
    assert main(['--checkpoint', str(source), '--dataset', roots[0], '--cache-dir',
                 str(tmp_path / 'cache'), '--out', str(out), *both]) == 2  # fmt: skip
    assert 'side_view_tokens' in capsys.readouterr().err
    assert main(['--checkpoint', str(source), '--dataset', roots[0], '--cache-dir',
                 str(tmp_path / 'cache'), '--out', str(out), '--dim', '999']) == 2  # fmt: skip
    assert 'exceeds' in capsys.readouterr().err
