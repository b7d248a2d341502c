"""DescriptorExtractor (fast CPU path), the rotation check and the model benchmark."""

import argparse
import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from forestlpr_ros.config import ForestLPRConfig, ModelConfig
from forestlpr_ros.errors import BadConfig, BadPointCloud
from forestlpr_ros.model.inference import (
    DescriptorExtractor,
    native_bf16,
    rotate_slices,
    rotation_consistency,
    smooth_activations,
    synthetic_slices,
)
from forestlpr_ros.model.network import build_model

TINY = ModelConfig(
    image_size=40,
    patch_size=8,
    embed_dim=32,
    depth=3,
    num_heads=2,
    levels=(1, 2, 3),
    output_dim=16,
)
CONFIG = ForestLPRConfig(model=TINY)


def extractor(precision: str = 'fp32') -> DescriptorExtractor:
    return DescriptorExtractor(build_model(TINY, 5, seed=0), CONFIG, precision=precision)


def test_describe_matches_the_eager_model():
    model = build_model(TINY, 5, seed=0).eval()
    fast = DescriptorExtractor(build_model(TINY, 5, seed=0), CONFIG, precision='fp32')
    stack = np.stack([synthetic_slices(5, 120, seed=s) for s in range(3)])
    with torch.no_grad():
        expected = model(torch.from_numpy(stack)).numpy()
    got = fast.describe_batch(stack)
    assert got.shape == (3, 16) and got.dtype == np.float32
    np.testing.assert_allclose(got, expected, atol=1e-6)
    np.testing.assert_allclose(fast.describe(stack[1]), expected[1], atol=1e-6)
    np.testing.assert_allclose(fast.describe_batch(list(stack)), expected, atol=1e-6)
    assert fast.describe_batch([]).shape == (0, 16)
    assert fast.threads >= 1 and torch.get_num_threads() == fast.threads


def test_bf16_path_keeps_the_descriptor():
    reference = extractor('fp32')
    fast = extractor('bf16')
    assert fast.precision == 'bf16' and fast.model.trunk_dtype == torch.bfloat16
    assert fast.model.projection.weight.dtype == torch.float32  # the head stays fp32
    stack = np.stack([synthetic_slices(5, 120, seed=s) for s in range(3)])
    a, b = reference.describe_batch(stack), fast.describe_batch(stack)
    np.testing.assert_allclose(np.linalg.norm(b, axis=1), 1.0, rtol=1e-5)
    assert np.min(np.sum(a * b, axis=1)) >= 0.999


def test_auto_measures_every_path_and_keeps_the_fastest_accurate_one():
    auto = extractor('auto')
    # Every path was built and checked; only the accurate ones were timed.
    eager = {'fp32', 'int8'} | ({'bf16'} if native_bf16() else set())
    if auto.path_cosines['int8'] < 0.999:  # the more accurate int8 only where int8 fails
        eager.add('int8_mlp')
    # A frozen twin is built only for an eager path that passed the accuracy check.
    passed = {path for path in eager if auto.path_cosines[path] >= 0.999}
    frozen = {f'{path}_frozen' for path in passed & {'fp32', 'bf16', 'int8'}}
    assert set(auto.path_cosines) == eager | frozen
    accurate = {path for path, cosine in auto.path_cosines.items() if cosine >= 0.999}
    assert set(auto.paths_ms) == accurate and 'fp32' in accurate
    assert auto.precision == min(auto.paths_ms, key=auto.paths_ms.get)
    assert auto.paths_ms[auto.precision] <= auto.paths_ms['fp32']
    assert auto.probe_cosine == auto.path_cosines[auto.precision]


@pytest.mark.parametrize('path', ['fp32_frozen', 'int8_frozen'])
def test_frozen_paths_match_their_eager_twin_and_take_any_batch(path):
    eager = extractor(path.removesuffix('_frozen'))
    frozen = extractor(path)
    assert frozen.precision == path and frozen.model.shape == (1, 5, 120, 120)
    stack = np.stack([synthetic_slices(5, 120, seed=s) for s in range(3)])
    one_by_one = np.stack([frozen.describe(slices) for slices in stack])  # the traced graph
    batched = frozen.describe_batch(stack)  # another shape: the eager twin
    np.testing.assert_allclose(batched, eager.describe_batch(stack), atol=1e-5)
    assert np.min(np.sum(one_by_one * batched, axis=1)) >= 0.9999


@pytest.mark.parametrize('path', ['int8', 'int8_mlp'])
def test_int8_paths_quantise_only_the_chosen_layers(path):
    reference = extractor('fp32')
    fast = extractor(path)
    assert fast.precision == path and fast.paths_ms == {}
    quantised = {n for n, m in fast.model.named_modules() if 'quantized' in type(m).__module__}
    expected = {f'backbone.blocks.{b}.mlp.fc1' for b in range(3)} | {
        f'backbone.blocks.{b}.mlp.fc2'
        for b in (1, 2)  # the later half: GELU inputs
    }
    if path == 'int8':
        expected |= {f'backbone.blocks.{b}.attn.qkv' for b in range(3)}
    assert {n.removesuffix('._packed_params') for n in quantised} == expected
    assert type(fast.model.projection).__module__.startswith('torch.nn.modules')
    stack = np.stack([synthetic_slices(5, 120, seed=s) for s in range(3)])
    a, b = reference.describe_batch(stack), fast.describe_batch(stack)
    np.testing.assert_allclose(np.linalg.norm(b, axis=1), 1.0, rtol=1e-5)
    assert np.min(np.sum(a * b, axis=1)) >= 0.99


def test_smoothing_moves_the_activation_range_into_the_weights_and_keeps_the_function():
    """Before int8, each qkv / fc1 input channel is divided inside the LayerNorm by
    sqrt(max|x| / max|W|) and its weight column multiplied by it: the same fp32 function, and
    (alpha 0.5) every channel's activation range equals its weight range afterwards."""
    model = build_model(TINY, 5, seed=0).eval()
    with torch.no_grad():  # channels of very different ranges, as trained LayerNorms have
        for block in model.backbone.blocks:
            for norm in (block.norm1, block.norm2):
                norm.weight.mul_(torch.logspace(-1, 1, norm.weight.numel()))
    inputs = torch.from_numpy(np.stack([synthetic_slices(5, 40, seed=s) for s in range(4)]))
    smoothed = smooth_activations(model, inputs)
    with torch.inference_mode():
        torch.testing.assert_close(smoothed(inputs), model(inputs), rtol=0, atol=2e-5)
    ranges = {}

    def record(module, args, _output):
        ranges[module] = args[0].abs().reshape(-1, args[0].shape[-1]).amax(dim=0)

    layers = [b.attn.qkv for b in smoothed.backbone.blocks] + [
        b.mlp.fc1 for b in smoothed.backbone.blocks
    ]
    hooks = [layer.register_forward_hook(record) for layer in layers]
    with torch.inference_mode():
        smoothed(inputs)
    for hook in hooks:
        hook.remove()
    for layer in layers:
        weight_range = layer.weight.abs().amax(dim=0)
        torch.testing.assert_close(ranges[layer], weight_range, rtol=1e-3, atol=0)
    before = model.backbone.blocks[0].norm1.weight
    assert not torch.allclose(smoothed.backbone.blocks[0].norm1.weight, before)


def test_bad_inputs_are_rejected():
    fast = extractor()
    with pytest.raises(BadConfig, match=r'\(B, 5, G, G\)'):
        fast.describe_batch(np.zeros((1, 4, 120, 120), np.float32))
    with pytest.raises(BadConfig, match=r'\(S, G, G\)'):
        fast.describe(np.zeros((120, 120), np.float32))
    bad = synthetic_slices(5, 120)
    bad[2, 3, 4] = np.nan
    with pytest.raises(BadPointCloud, match='NaN'):
        fast.describe(bad)
    with pytest.raises(BadConfig, match='precision'):
        DescriptorExtractor(build_model(TINY, 5), CONFIG, precision='int4')
    with pytest.raises(BadConfig, match='slices'):
        DescriptorExtractor(build_model(TINY, 4), CONFIG)


def test_rotate_slices():
    stack = synthetic_slices(2, 20, seed=1)
    np.testing.assert_array_equal(rotate_slices(stack, 90), np.rot90(stack, 1, axes=(1, 2)))
    np.testing.assert_array_equal(rotate_slices(stack, -90), np.rot90(stack, 3, axes=(1, 2)))
    np.testing.assert_array_equal(rotate_slices(stack, 360), stack)
    # A smooth image turned by 30 degrees and back is recovered inside the disc.
    y, x = np.mgrid[0:41, 0:41] - 20.0
    smooth = np.exp(-((x - 5) ** 2 + (y + 3) ** 2) / 40.0).astype(np.float32)[None]
    back = rotate_slices(rotate_slices(smooth, 30.0), -30.0)
    inside = x**2 + y**2 < 15**2
    assert np.abs(back - smooth)[0][inside].max() < 0.05
    # The peak moves by 30 degrees about the centre.
    turned = rotate_slices(smooth, 30.0)[0]
    py, px = np.unravel_index(np.argmax(turned), turned.shape)
    angle = np.degrees(np.arctan2(py - 20.0, px - 20.0) - np.arctan2(-3.0, 5.0))
    assert abs(abs((angle + 180) % 360 - 180) - 30.0) < 6.0


def test_rotation_consistency_measures_cosines():
    fast = extractor()
    stack = synthetic_slices(5, 120, seed=2)
    result = rotation_consistency(fast.describe, stack, angles_deg=(0.0, 90.0, 45.0))
    assert set(result) == {0.0, 90.0, 45.0}
    assert result[0.0] == pytest.approx(1.0, abs=1e-6)
    assert all(-1.0 <= value <= 1.0 + 1e-6 for value in result.values())
    # An exactly rotation-invariant descriptor scores 1 at every angle.
    invariant = rotation_consistency(
        lambda s: np.array([s.sum(), (s**2).sum()]), stack, angles_deg=(90.0, 180.0)
    )
    assert invariant == {90.0: pytest.approx(1.0), 180.0: pytest.approx(1.0)}


def test_bench_run_reports_the_contract_keys():
    from forestlpr_ros.bench import BENCHMARKS
    from forestlpr_ros.bench import model as bench

    assert BENCHMARKS['model'] == 'model'
    parser = argparse.ArgumentParser()
    bench.add_arguments(parser)
    # One thread: two OpenMP threads are slow when the shared test machine is busy.
    args = parser.parse_args(['--preset', 'cpu', '--runs', '2', '--threads', '1', '--no-rss'])
    threads = torch.get_num_threads()
    try:
        result = bench.run(args)
    finally:
        torch.set_num_threads(threads)
    assert result['preset'] == 'cpu' and result['dim'] == 512
    assert result['ms_per_submap'] > 0 and result['cosine_to_fp32'] >= 0.999
    assert 'cpu' in bench.format_result(result)


@pytest.mark.slow
def test_bench_memory_probe_runs_in_a_fresh_process():
    completed = subprocess.run(
        [
            sys.executable,
            '-m',
            'forestlpr_ros.bench.model',
            '--rss-probe',
            json.dumps({'preset': 'cpu', 'precision': 'auto', 'threads': 1}),
        ],
        capture_output=True,
        text=True,
        check=True,
        timeout=300,
    )
    memory = json.loads(completed.stdout.strip().splitlines()[-1])
    assert 100 < memory['rss_mb'] <= memory['rss_peak_mb'] < 2000


def test_bench_model_offers_every_path():
    import argparse

    from forestlpr_ros.bench import model as bench_model
    from forestlpr_ros.model.inference import PATHS

    parser = argparse.ArgumentParser()
    bench_model.add_arguments(parser)
    offered = next(a for a in parser._actions if a.dest == 'precision').choices
    assert set(offered) == {'auto', *PATHS}
