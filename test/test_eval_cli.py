"""`forestlpr evaluate` end to end on a tiny Wild-Places-layout dataset written in tmp_path."""

import json

import numpy as np
import pytest
from synthetic_forest import loop_trajectory, make_forest, synthetic_sequence

from forestlpr_ros.cli.main import main
from forestlpr_ros.io.pcd import write_pcd
from forestlpr_ros.io.poses import write_poses_csv


def write_sequence(folder, stamps_ns, poses, clouds):
    (folder / 'Clouds').mkdir(parents=True)
    for stamp, cloud in zip(stamps_ns, clouds):
        write_pcd(folder / 'Clouds' / f'{stamp}.pcd', cloud)
    write_poses_csv(folder / 'poses.csv', stamps_ns, poses)


@pytest.fixture(scope='module')
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp('dataset')
    forest = make_forest(seed=2)
    for name, (count, laps, seed) in {'S-01': (24, 2, 0), 'S-02': (12, 1, 1)}.items():
        stamps_ns, poses = loop_trajectory(count, laps=laps, seed=seed)
        clouds = synthetic_sequence(forest, stamps_ns, poses, seed=seed, num_points=20_000)
        write_sequence(root / 'grove' / name, stamps_ns, poses, clouds)
    return root


def run_json(capsys, argv):
    code = main(argv)
    captured = capsys.readouterr()
    assert code == 0, captured.err
    return json.loads(captured.out)


@pytest.mark.slow
def test_evaluate_peers_end_to_end(dataset, tmp_path, capsys):
    out = tmp_path / 'out'
    argv = [
        'evaluate', '--dataset', str(dataset), '--methods', 'scancontext,mapclosures',
        '--time-window-s', '100', '--out', str(out), '--json',
    ]  # fmt: skip
    data = run_json(capsys, argv)
    assert set(data['intra']) == {'scancontext', 'mapclosures'}
    assert set(data['intra']['scancontext']) == {'S-01', 'S-02'}
    for method in ('scancontext', 'mapclosures'):
        for cell in data['intra'][method].values():
            assert set(cell) == {'r1', 'f1'}
        s01 = data['intra'][method]['S-01']
        assert 0 <= s01['r1'] <= 1 and 0 <= s01['f1'] <= 1
        # S-02 is one lap of 110 s: with a 100 s window its queries have no revisit
        assert data['intra'][method]['S-02'] == {'r1': None, 'f1': None}
        cell = data['inter'][method]['grove']
        assert set(cell) == {'r1', 'mrr'} and 0 <= cell['r1'] <= cell['mrr'] <= 1
    assert data['intra']['scancontext']['S-01']['r1'] >= 0.7
    assert data['inter']['scancontext']['grove']['r1'] >= 0.5
    assert len(data['inter_pairs']['scancontext']['grove']) == 2
    report = (out / 'report.md').read_text()
    assert '| scancontext |' in report and 'S-01 F1' in report and 'grove R@1' in report
    assert json.loads((out / 'results.json').read_text())['intra'] == data['intra']
    plots = {p.name for p in (out / 'plots').iterdir()}
    assert {'pr_S-01.png', 'r1_vs_distance_S-01.png', 'matches_mapclosures_S-01.png'} <= plots
    raw = np.load(out / 'raw' / 'scancontext' / 'S-01.npz')
    assert raw['top1_index'].shape == raw['query_index'].shape
    cache = dataset / '.cache' / 'forestlpr'
    assert len(list((cache / 'mapclosures').glob('*.npy'))) == 4  # 2 intra + 2 pairs

    # a re-run reads every output from the cache and gives the same numbers
    again = run_json(capsys, argv[:-3] + ['--out', str(tmp_path / 'again'), '--json'])
    assert again['intra'] == data['intra'] and again['inter'] == data['inter']
    assert again['timings_s']['intra'] < data['timings_s']['intra']


def test_text_table_and_sequence_filter(dataset, tmp_path, capsys):
    code = main([
        'evaluate', '--dataset', str(dataset), '--methods', 'scancontext', '--sequences',
        'S-01', '--time-window-s', '100', '--out', str(tmp_path / 'o'), '--no-plots',
        '--no-cache',
    ])  # fmt: skip
    out = capsys.readouterr().out
    assert code == 0
    assert (
        '### Intra-sequence' in out
        and '| Method | S-01 F1 | S-01 R@1 | Mean F1 | Mean R@1 |' in out
    )
    assert 'S-02' not in out.split('### Sequences')[0]


def test_bad_inputs_are_one_line_errors(dataset, tmp_path, capsys):
    base = ['evaluate', '--dataset', str(dataset), '--out', str(tmp_path / 'o')]
    assert main(base + ['--sequences', 'nope', '--methods', 'scancontext']) == 1
    assert "no sequence 'nope'" in capsys.readouterr().err
    assert main(base + ['--checkpoint', str(tmp_path / 'missing.pt')]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith('forestlpr evaluate: error:') and 'missing.pt' in err and '\n' not in err
    assert main(base + ['--methods', 'pointnetvlad']) == 1
    assert "unknown method 'pointnetvlad'" in capsys.readouterr().err


def save_random_model(path, variant, seed):
    from forestlpr_ros.config import ForestLPRConfig, with_overrides
    from forestlpr_ros.model.checkpoint import save_checkpoint
    from forestlpr_ros.model.network import build_model
    from forestlpr_ros.model.presets import model_preset

    # a slimmed cpu preset: the test checks the wiring, not the network
    small = dict(variant=variant, embed_dim=96, depth=3, levels=(1, 2, 3), output_dim=128)
    config = ForestLPRConfig(model=model_preset('cpu', **small))
    # a coarse cloth keeps CSF fast on the tiny test clouds
    config = with_overrides(config, {'preprocess.csf.cloth_resolution': 1.0})
    model = build_model(config.model, config.bev.num_slices, seed=seed)
    save_checkpoint(path, model, config, {'note': 'random weights for the evaluation tests'})
    return path


@pytest.mark.slow
def test_evaluate_model_and_ablation(dataset, tmp_path, capsys):
    runs = tmp_path / 'runs'
    for variant, seed in (('paper', 0), ('single', 1)):
        (runs / variant).mkdir(parents=True)
        save_random_model(runs / variant / 'best.pt', variant, seed)
    cache = tmp_path / 'cache'
    base = ['evaluate', '--dataset', str(dataset), '--time-window-s', '100', '--no-plots',
            '--cache-dir', str(cache), '--methods', 'forestlpr,scancontext_star',
            '--precision', 'fp32']  # fmt: skip
    # the ablation: a folder of runs -> one row per variant, all in one pass over the submaps
    data = run_json(
        capsys,
        base + ['--ablation', '--checkpoint', str(runs), '--out', str(tmp_path / 'abl'), '--json'],
    )
    assert set(data['intra']) == {'forestlpr:paper', 'forestlpr:single', 'scancontext_star'}
    assert data['inference_paths'] == {'forestlpr:paper': 'fp32', 'forestlpr:single': 'fp32'}
    assert data['cpu_model']
    for method in data['intra']:
        cell = data['intra'][method]['S-01']
        assert 0 <= cell['r1'] <= 1 and 0 <= cell['f1'] <= 1
        inter = data['inter'][method]['grove']
        assert 0 <= inter['r1'] <= inter['mrr'] <= 1
    descriptors = sorted((cache / 'forestlpr').glob('*.npy'))
    assert len(descriptors) == 4  # two variants x two sequences
    assert {np.load(d).shape for d in descriptors} == {(24, 128), (12, 128)}
    # scancontext_star read the models' preprocessing: the same input for both
    assert len(list((cache / 'scancontext_star').glob('*.npy'))) == 2
    report = (tmp_path / 'abl' / 'report.md').read_text()
    assert '| forestlpr:paper |' in report and '| forestlpr:single |' in report

    # one checkpoint, row 'forestlpr': its descriptors come from the ablation's cache
    again = run_json(
        capsys,
        base + ['--checkpoint', str(runs / 'paper' / 'best.pt'), '--out', str(tmp_path / 'one'),
                '--json'],
    )  # fmt: skip
    assert set(again['intra']) == {'forestlpr', 'scancontext_star'}
    assert again['intra']['forestlpr'] == data['intra']['forestlpr:paper']
    assert again['inter']['scancontext_star'] == data['inter']['scancontext_star']
    assert again['timings_s']['describe'] < data['timings_s']['describe'] / 3


@pytest.mark.slow
def test_evaluate_closures_scores_each_pipeline_and_the_second_session(dataset, tmp_path, capsys):
    out = tmp_path / 'closures'
    argv = [
        'evaluate', '--dataset', str(dataset), '--methods', 'forestlpr,scancontext,mapclosures',
        '--time-window-s', '100', '--closures', '--sessions', '--no-intra', '--no-inter',
        '--cache-dir', str(tmp_path / 'cache'), '--out', str(out), '--json',
        '--set', 'verification.rerank_top_k=10',
    ]  # fmt: skip
    data = run_json(capsys, argv)
    assert 'intra' not in data and 'inter' not in data
    keys = {
        'precision', 'recall', 'closures', 'false', 'median_translation_error_m',
        'median_rotation_error_deg', 'ms_per_submap',
    }  # fmt: skip
    assert set(data['closures']) == {'forestlpr', 'scancontext', 'mapclosures'}
    for rows in data['closures'].values():
        assert set(rows) == {'S-01', 'S-02'}
        for row in rows.values():
            assert keys <= set(row)
            assert row['ms_per_submap'] > 0
            assert 0 <= row['false'] <= row['closures']
            assert len(row['false_distances_m']) == row['false']
        # S-01 goes round twice: its second lap revisits the first one
        assert rows['S-01']['revisits'] > 0
    verified = data['closures']['scancontext']['S-01']
    assert verified['closures'] > 0 and verified['precision'] == 1.0 and verified['recall'] > 0
    assert verified['median_translation_error_m'] < 0.3
    # the second session: S-02 queries the database of S-01, no time exclusion across runs
    session = data['closures_sessions']['forestlpr']['S-02 after S-01']
    assert session['revisits'] == 12 and keys <= set(session)
    assert data['closures_sessions']['scancontext']['S-02 after S-01']['revisits_found'] > 0
    assert (out / 'plots' / 'closures_S-01.png').read_bytes()[:4] == b'\x89PNG'
    assert (out / 'plots' / 'closures_S-02_after_S-01.png').is_file()
    assert 'Published loop closures' in (out / 'report.md').read_text()
    # the per-submap work is cached: a second run reads it back and scores the same
    again = run_json(capsys, argv)

    def scores(payload):
        return {
            method: {seq: {k: v for k, v in row.items() if not k.startswith('ms_')}
                     for seq, row in rows.items()}
            for method, rows in payload['closures'].items()
        }  # fmt: skip

    assert scores(again) == scores(data)
