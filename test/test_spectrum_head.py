"""The ring-spectrum head's fit (forestlpr_ros.training.spectrum_head) on synthetic features."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from forestlpr_ros.errors import BadConfig, BadDataset
from forestlpr_ros.training.loss import supervised_contrastive_loss, threshold_loss
from forestlpr_ros.training.spectrum_head import (
    Features,
    HeadSettings,
    combined,
    fit_head,
    pair_labels,
)


def test_pair_labels_are_positives_near_in_one_world_and_negatives_far_or_elsewhere():
    worlds = np.array([0, 0, 0, 1])
    positions = np.array([[0.0, 0.0], [2.0, 0.0], [11.0, 0.0], [0.0, 0.0]])
    labels = pair_labels(worlds, positions, positive_m=3.0, negative_m=8.0)
    assert labels.tolist() == [
        [0, 1, -1, -1],
        [1, 0, -1, -1],
        [-1, -1, 0, -1],
        [-1, -1, -1, 0],
    ]
    # 3-8 m apart in one world: neither
    labels = pair_labels(worlds[:2], np.array([[0.0, 0.0], [5.0, 0.0]]), 3.0, 8.0)
    assert labels.tolist() == [[0, 0], [0, 0]]


def test_contrastive_loss_falls_as_positives_come_closer():
    labels = torch.tensor([[0, 1, -1], [1, 0, -1], [-1, -1, 0]])
    apart = torch.nn.functional.normalize(
        torch.tensor([[1.0, 0.0], [0.0, 1.0], [1.0, 0.1]]), dim=1
    )
    together = torch.nn.functional.normalize(
        torch.tensor([[1.0, 0.0], [0.9, 0.1], [-1.0, 0.1]]), dim=1
    )
    assert supervised_contrastive_loss(together, labels, 0.1) < supervised_contrastive_loss(
        apart, labels, 0.1
    )
    none = torch.zeros(3, 3, dtype=torch.long)
    assert float(supervised_contrastive_loss(together, none, 0.1)) == 0.0


def test_threshold_loss_asks_one_similarity_to_part_every_positive_from_every_hard_negative():
    labels = torch.tensor([[0, 1, -1, -1], [1, 0, -1, -1], [-1, -1, 0, 1], [-1, -1, 1, 0]])

    def unit(rows):
        return torch.nn.functional.normalize(torch.tensor(rows), dim=1)

    # each anchor's positive is nearer than its negatives, but the first pair is less similar
    # (0.8) than the second pair's hardest negative is to it (0.9): ranked, not parted
    ranked = unit([[1.0, 0.0], [0.8, 0.6], [0.6, 0.8], [0.436, 0.9]])
    parted = unit([[1.0, 0.0], [0.99, 0.14], [-0.14, 0.99], [0.0, 1.0]])
    at = torch.tensor(0.5)
    assert threshold_loss(parted, labels, at, 0.05) < threshold_loss(ranked, labels, at, 0.05)
    assert float(threshold_loss(parted, labels, at, 0.05)) < 1e-3
    # the threshold itself learns: between the positives and the hardest negatives
    threshold = torch.nn.Parameter(torch.tensor(0.99))
    optimiser = torch.optim.SGD([threshold], lr=0.01)
    for _ in range(200):
        optimiser.zero_grad()
        threshold_loss(parted, labels, threshold, 0.05).backward()
        optimiser.step()
    assert 0.14 < float(threshold.detach()) < 0.99
    none = torch.zeros(4, 4, dtype=torch.long)
    assert float(threshold_loss(parted, none, at, 0.05)) == 0.0


def synthetic_worlds(seed: int, worlds: int = 4, per_world: int = 120) -> Features:
    """Pooled descriptors that name only the world; spectra whose few informative values say
    where in it (a smooth function of position), beside stronger noise."""
    rng = np.random.default_rng(seed)
    pooled, spectra, world_ids, positions = [], [], [], []
    for w in range(worlds):
        place = rng.uniform(0.0, 25.0, (per_world, 2))
        world_vector = rng.normal(size=8)
        pooled.append(world_vector + 0.05 * rng.normal(size=(per_world, 8)))
        informative = np.concatenate(
            [np.cos(place / 4.0), np.sin(place / 4.0), np.cos(place / 7.0)], axis=1
        )
        # the strongest variation is noise: the principal axes the fit starts from miss where
        noise = np.concatenate(
            [2.0 * rng.normal(size=(per_world, 6)), 0.3 * rng.normal(size=(per_world, 34))], 1
        )
        spectra.append(np.concatenate([informative, noise], axis=1))
        world_ids.append(np.full(per_world, w))
        positions.append(place)

    def unit(rows):
        x = np.concatenate(rows).astype(np.float32)
        return x / np.linalg.norm(x, axis=1, keepdims=True)

    return Features(
        unit(pooled),
        unit(spectra),
        np.concatenate(world_ids),
        np.concatenate(positions),
        [per_world] * worlds,
    )


def nearest_place_hits(features: Features, projection, bias, weight: float) -> float:
    """Share of submaps whose nearest other submap (by the combined descriptor) is in the
    same world within 3 m."""
    described = combined(
        torch.from_numpy(features.pooled),
        torch.from_numpy(features.spectra),
        projection,
        bias,
        weight,
    ).numpy()
    similarity = described @ described.T
    np.fill_diagonal(similarity, -np.inf)
    nearest = similarity.argmax(axis=1)
    gaps = np.linalg.norm(features.positions - features.positions[nearest], axis=1)
    return float(np.mean((features.worlds == features.worlds[nearest]) & (gaps <= 3.0)))


def test_the_fit_learns_where_in_a_world_from_the_spectra_and_keeps_its_best_step():
    train, val = synthetic_worlds(0), synthetic_worlds(1)
    settings = HeadSettings(
        dim=4, weight=0.7, steps=150, lr=3e-2, batch_size=96, others=32, validate_every=50
    )

    def score(projection, bias, reduction):
        return {
            'score': nearest_place_hits(val, projection, bias, settings.weight),
            'intra_r1': 0.0,
            'intra_f1': 0.0,
            'inter_r1': 0.0,
        }

    fit = fit_head(train, settings, score)
    assert fit['projection'].shape == (4, 46) and fit['bias'].shape == (4,)
    assert [entry['step'] for entry in fit['curve']] == [0, 50, 100, 150]
    start = fit['curve'][0]['score']
    assert fit['validation']['score'] == max(entry['score'] for entry in fit['curve'])
    assert fit['validation']['score'] > start + 0.15
    assert score(fit['projection'], fit['bias'], None)['score'] == fit['validation']['score']
    assert all(0.0 < entry['threshold'] < 1.0 for entry in fit['curve'][1:])


def test_bad_settings_and_data_get_clear_errors():
    with pytest.raises(BadConfig, match='spectrum_head.weight'):
        HeadSettings(weight=1.0)
    with pytest.raises(BadConfig, match='negative_m'):
        HeadSettings(positive_m=5.0, negative_m=4.0)
    one_world = synthetic_worlds(0, worlds=1)
    with pytest.raises(BadDataset, match='two training worlds'):
        fit_head(one_world, HeadSettings(dim=4, steps=1), lambda *_: {'score': 0.0})
    with pytest.raises(BadDataset, match='principal axes'):
        fit_head(synthetic_worlds(0), HeadSettings(dim=100, steps=1), lambda *_: {'score': 0.0})


def cloud_worlds(tmp_path, seeds=(2, 3)) -> list[str]:
    """Small simulated worlds on disk (one sequence of 12 submaps, two laps, each), as the
    commands that read datasets take them."""
    from synthetic_forest import loop_trajectory, make_forest
    from synthetic_forest import synthetic_sequence as synthetic_clouds

    from forestlpr_ros.io.pcd import write_pcd
    from forestlpr_ros.io.poses import write_poses_csv

    roots = []
    for seed in seeds:
        root = tmp_path / f'world{seed}'
        stamps_ns, poses = loop_trajectory(12, laps=2, seed=seed)
        clouds = synthetic_clouds(make_forest(seed=seed), stamps_ns, poses, seed=seed,
                                  num_points=20_000)  # fmt: skip
        folder = root / 'grove' / 'S-01'
        (folder / 'Clouds').mkdir(parents=True)
        for stamp, cloud in zip(stamps_ns, clouds):
            write_pcd(folder / 'Clouds' / f'{stamp}.pcd', cloud)
        write_poses_csv(folder / 'poses.csv', stamps_ns, poses)
        roots.append(str(root))
    return roots


@pytest.mark.slow
def test_the_command_fits_a_head_into_a_checkpoint_that_whitening_keeps(tmp_path, capsys):
    """``python -m forestlpr_ros.training.spectrum_head`` on two small simulated worlds: the
    result has ``model.ring_spectrum_dim`` axes in its buffers (the fit's best, not the
    initial ones; a turned copy of every training BEV beside it), describes with D =
    output_dim + dim, records the fit in its metadata and keeps the head through a
    whitening; a GeM checkpoint gets a clear error."""
    import dataclasses
    import json

    from test_training import TINY_MODEL

    from forestlpr_ros.config import ForestLPRConfig, with_overrides
    from forestlpr_ros.model.checkpoint import load_checkpoint, save_checkpoint
    from forestlpr_ros.model.network import build_model
    from forestlpr_ros.training.spectrum_head import main
    from forestlpr_ros.training.whitening import whitened_checkpoint

    roots = cloud_worlds(tmp_path)
    model_config = dataclasses.replace(
        TINY_MODEL, stem='polar', pooling='rings', ring_spectrum_harmonics=2
    )
    config = with_overrides(
        ForestLPRConfig(model=model_config), {'preprocess.csf.cloth_resolution': 1.0}
    )
    source = tmp_path / 'source.pt'
    model = build_model(config.model, 5, seed=3)
    save_checkpoint(source, model, config)
    out, cache = tmp_path / 'headed.pt', str(tmp_path / 'cache')
    common = ['--cache-dir', cache, '--dim', '4', '--steps', '4', '--validate-every', '2',
              '--batch-size', '16', '--others', '8', '--time-window-s', '5']  # fmt: skip
    code = main(['--checkpoint', str(source), '--dataset', roots[0], '--dataset', roots[1],
                 '--val-dataset', roots[0], '--out', str(out), '--json', '--turned-copies', '1',
                 *common])  # fmt: skip
    captured = capsys.readouterr()
    assert code == 0, captured.err
    fitted = json.loads(captured.out)
    assert [entry['step'] for entry in fitted['curve']] == [0, 2, 4]
    assert fitted['worlds'] == 2 and fitted['settings']['dim'] == 4
    assert fitted['descriptors'] == 2 * fitted['submaps'] == 2 * 2 * 12
    headed = load_checkpoint(out)
    assert headed.config.model.ring_spectrum_dim == 4
    assert headed.config.model.ring_spectrum == 0.7
    assert headed.metadata['spectrum_head']['step'] == fitted['step']
    projection = headed.model.spectrum_projection
    assert not torch.equal(projection, torch.eye(*projection.shape))
    with torch.no_grad():
        described = headed.model(torch.rand(2, 5, 40, 40))
    assert described.shape == (2, config.model.output_dim + 4)
    whitened = tmp_path / 'whitened.pt'
    whitened_checkpoint(out, [roots[0], roots[1]], cache, whitened, time_window_s=5.0)
    kept = load_checkpoint(whitened)
    assert kept.config.model.whitening and kept.config.model.ring_spectrum_dim == 4
    assert torch.equal(kept.model.spectrum_projection, projection)
    learnt = tmp_path / 'reduced.pt'
    code = main(['--checkpoint', str(source), '--dataset', roots[0], '--dataset', roots[1],
                 '--val-dataset', roots[1], '--out', str(learnt), '--learn-reduce', '--lr',
                 '1e-2', *common])  # fmt: skip
    assert code == 0, capsys.readouterr().err
    reduced = load_checkpoint(learnt)
    assert reduced.config.model.ring_spectrum_reduce
    assert reduced.metadata['spectrum_head']['settings']['learn_reduce']
    pooling = reduced.model.ring_pooling.reduce.weight
    assert reduced.model.spectrum_reduce_weight.shape == pooling.shape
    # the best step's reduction is kept: the pooling's own at step 0, a moved one after it
    moved = not torch.equal(reduced.model.spectrum_reduce_weight, pooling)
    assert moved == (reduced.metadata['spectrum_head']['step'] > 0)
    with torch.no_grad():
        assert reduced.model(torch.rand(2, 5, 40, 40)).shape == (2, config.model.output_dim + 4)
    # a whitening keeps the head's own reduction too
    whitened_checkpoint(learnt, [roots[0], roots[1]], cache, whitened, time_window_s=5.0)
    kept = load_checkpoint(whitened)
    assert kept.config.model.ring_spectrum_reduce
    assert torch.equal(kept.model.spectrum_reduce_weight, reduced.model.spectrum_reduce_weight)
    # a later run continues from that head: its step 0 is the head it starts from
    continued = tmp_path / 'continued.pt'
    capsys.readouterr()
    code = main(['--checkpoint', str(learnt), '--dataset', roots[0], '--dataset', roots[1],
                 '--val-dataset', roots[1], '--out', str(continued), '--learn-reduce', '--lr',
                 '1e-2', '--start-from-head', '--seed', '1', '--json', *common])  # fmt: skip
    captured = capsys.readouterr()
    assert code == 0, captured.err
    again = json.loads(captured.out)
    best = reduced.metadata['spectrum_head']['validation']['score']
    assert again['started_from_head'] and again['curve'][0]['score'] == pytest.approx(best)
    assert again['validation']['score'] >= again['curve'][0]['score']
    if again['step'] == 0:  # nothing better found: the head it started from, kept
        assert torch.equal(load_checkpoint(continued).model.spectrum_projection,
                           reduced.model.spectrum_projection)  # fmt: skip
    # without the same reduction setting, or from a checkpoint without a head: refused
    for checkpoint, flags in ((learnt, ['--no-learn-reduce']), (source, [])):
        code = main(['--checkpoint', str(checkpoint), '--dataset', roots[0], '--dataset',
                     roots[1], '--val-dataset', roots[1], '--out', str(tmp_path / 'x.pt'),
                     '--start-from-head', *flags, *common])  # fmt: skip
        assert code == 2 and '--start-from-head' in capsys.readouterr().err
    assert not (tmp_path / 'x.pt').exists()
    gem = tmp_path / 'gem.pt'
    save_checkpoint(gem, build_model(TINY_MODEL, 5, seed=0), ForestLPRConfig(model=TINY_MODEL))
    refused = tmp_path / 'no.pt'
    code = main(['--checkpoint', str(gem), '--dataset', roots[0], '--dataset', roots[1],
                 '--val-dataset', roots[0], '--out', str(refused), *common])  # fmt: skip
    assert code == 2 and "pooling 'rings'" in capsys.readouterr().err
    assert not refused.exists()
