"""Descriptor extraction speed and memory of a model preset (one submap, batch 1).

Times :class:`DescriptorExtractor` (the fast CPU path) and, as its peer in the same run,
the plain fp32 eager model; both get the same synthetic BEV stack (speed does not depend on
content). The resident memory is measured in a fresh subprocess that imports the package,
builds the extractor and describes a few submaps, so it counts only what holding the model
costs (Python, torch, timm, weights, activations).
"""

from __future__ import annotations

import argparse
import gc
import json
import statistics
import subprocess
import sys
import time
from typing import Any

from forestlpr_ros.model.inference_paths import PATHS

DEFAULT_RUNS = {'cpu': 20, 'paper': 3}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('--preset', choices=['cpu', 'paper'], default='cpu', help='model preset')
    parser.add_argument(
        '--checkpoint', metavar='FILE', help='time these weights (default: random init)'
    )
    parser.add_argument('--runs', type=int, help='timed runs (default: cpu 20, paper 3)')
    parser.add_argument('--threads', type=int, help='torch threads (default: all cores)')
    parser.add_argument(
        '--precision',
        choices=['auto', *PATHS],
        default='auto',
        help="inference path; 'auto' measures them all and keeps the fastest accurate one",
    )
    parser.add_argument('--no-rss', action='store_true', help='skip the memory subprocess')


def _build(preset: str, checkpoint: str | None):
    from forestlpr_ros.config import ForestLPRConfig
    from forestlpr_ros.model.checkpoint import load_checkpoint
    from forestlpr_ros.model.network import build_model
    from forestlpr_ros.model.presets import model_preset

    if checkpoint:
        loaded = load_checkpoint(checkpoint)
        return loaded.model, loaded.config
    config = ForestLPRConfig(model=model_preset(preset))
    return build_model(config.model, config.bev.num_slices, seed=0), config


def _interleaved_ms(
    functions: dict[str, Any], slices, runs: int, warmup: int
) -> dict[str, tuple[float, float]]:
    """(median, min) ms of each function, the runs alternating between them so that a change
    of the machine's speed during the measurement (other jobs, a shared host) hits all."""
    for fn in functions.values():
        for _ in range(warmup):
            fn(slices)
    times: dict[str, list[float]] = {name: [] for name in functions}
    for _ in range(runs):
        for name, fn in functions.items():
            start = time.perf_counter()
            fn(slices)
            times[name].append((time.perf_counter() - start) * 1e3)
    return {name: (statistics.median(t), min(t)) for name, t in times.items()}


def _memory_mb() -> tuple[float, float]:
    """(current, peak) resident set size of this process in MB (Linux /proc)."""
    values = {}
    try:
        with open('/proc/self/status') as handle:
            for line in handle:
                key, _, rest = line.partition(':')
                if key in ('VmRSS', 'VmHWM'):
                    values[key] = float(rest.split()[0]) / 1024.0
    except OSError:
        import resource

        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
        return peak, peak
    return values.get('VmRSS', 0.0), values.get('VmHWM', 0.0)


def _rss_probe(options: dict[str, Any]) -> dict[str, float]:
    """Run in the subprocess: hold the extractor, describe a few submaps, report memory."""
    from forestlpr_ros.model.inference import (
        DescriptorExtractor,
        release_free_memory,
        synthetic_slices,
    )

    model, config = _build(options['preset'], options.get('checkpoint'))
    extractor = DescriptorExtractor(
        model, config, precision=options['precision'], threads=options.get('threads')
    )
    del model  # what a node keeps is the extractor
    gc.collect()
    release_free_memory()
    slices = synthetic_slices(config.bev.num_slices, config.bev.grid_cells)
    for _ in range(3):
        extractor.describe(slices)
    rss, peak = _memory_mb()
    return {'rss_mb': round(rss, 1), 'rss_peak_mb': round(peak, 1)}


def measure_rss(options: dict[str, Any]) -> dict[str, float]:
    """Memory of a fresh process holding only the model (see :func:`_rss_probe`)."""
    completed = subprocess.run(
        [sys.executable, '-m', 'forestlpr_ros.bench.model', '--rss-probe', json.dumps(options)],
        capture_output=True,
        text=True,
        check=False,
        timeout=600,
    )
    if completed.returncode != 0:
        raise RuntimeError(f'memory probe failed: {completed.stderr.strip()[-2000:]}')
    return json.loads(completed.stdout.strip().splitlines()[-1])


def run(args: argparse.Namespace) -> dict[str, Any]:
    import numpy as np
    import torch

    from forestlpr_ros.bench.machine import cpu_model
    from forestlpr_ros.model.inference import DescriptorExtractor, native_bf16, synthetic_slices

    runs = args.runs or DEFAULT_RUNS[args.preset]
    warmup = 3 if args.preset == 'cpu' else 1
    model, config = _build(args.preset, args.checkpoint)
    extractor = DescriptorExtractor(model, config, precision=args.precision, threads=args.threads)
    slices = synthetic_slices(config.bev.num_slices, config.bev.grid_cells)
    batch = torch.from_numpy(slices[None])

    def eager(_slices):
        with torch.inference_mode():
            return model(batch)

    timed = _interleaved_ms({'fast': extractor.describe, 'eager': eager}, slices, runs, warmup)
    (fast_ms, fast_min), (eager_ms, _) = timed['fast'], timed['eager']
    probes = np.stack(
        [synthetic_slices(config.bev.num_slices, config.bev.grid_cells, s) for s in range(3)]
    )
    with torch.inference_mode():
        reference = model(torch.from_numpy(probes)).numpy()
    fast = np.stack([extractor.describe(probe) for probe in probes])  # the node's batch of 1
    cosine = float(np.min(np.sum(fast * reference, axis=1)))
    result: dict[str, Any] = {
        'preset': args.preset,
        'ms_per_submap': round(fast_ms, 2),
        'ms_min': round(fast_min, 2),
        'ms_fp32_eager': round(eager_ms, 2),
        'speedup': round(eager_ms / fast_ms, 2),
        'cosine_to_fp32': round(cosine, 6),
        'precision': extractor.precision,
        'paths_ms': extractor.paths_ms,
        'path_cosines': extractor.path_cosines,
        'native_bf16': native_bf16(),
        'cpu_capability': torch.backends.cpu.get_cpu_capability(),
        'cpu_model': cpu_model(),
        'threads': extractor.threads,
        'runs': runs,
        'dim': model.output_dim,
        'slices': config.bev.num_slices,
        'image_size': config.model.image_size,
        'patch_size': config.model.patch_size,
        'tokens_per_slice': model.num_patches + 2,
        'params_m': round(sum(p.numel() for p in model.parameters()) / 1e6, 2),
        'checkpoint': args.checkpoint or None,
    }
    if not args.no_rss:
        result.update(
            measure_rss(
                {
                    'preset': args.preset,
                    'checkpoint': args.checkpoint,
                    'precision': args.precision,
                    'threads': args.threads,
                }
            )
        )
    return result


def format_result(result: dict[str, Any]) -> str:
    lines = [
        f'model preset {result["preset"]!r}: {result["ms_per_submap"]:.1f} ms per submap '
        f'({result["precision"]}, {result["threads"]} threads, median of {result["runs"]}), '
        f'fp32 eager {result["ms_fp32_eager"]:.1f} ms (x{result["speedup"]:.2f}), '
        f'cosine to fp32 {result["cosine_to_fp32"]:.6f}',
        '  paths timed at start-up (ms): '
        + (', '.join(f'{k} {v:.1f}' for k, v in result['paths_ms'].items()) or 'none (fixed)')
        + f'; CPU {result["cpu_model"]}, native bf16 {result["native_bf16"]}',
        f'  D = {result["dim"]}, {result["slices"]} slices of {result["image_size"]} px, '
        f'patch {result["patch_size"]} ({result["tokens_per_slice"]} tokens), '
        f'{result["params_m"]} M parameters',
    ]
    if 'rss_mb' in result:
        lines.append(f'  RSS {result["rss_mb"]:.0f} MB (peak {result["rss_peak_mb"]:.0f} MB)')
    return '\n'.join(lines)


if __name__ == '__main__':
    if len(sys.argv) == 3 and sys.argv[1] == '--rss-probe':
        print(json.dumps(_rss_probe(json.loads(sys.argv[2]))))
