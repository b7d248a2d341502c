"""Time preprocessing (denoise, ground, height, band) on a forest-like submap, against CSF.

A generated forest-like cloud (forestlpr_ros.bench.clouds: 60 m across, z from about -2 m
to 20 m, most points near the sensor, true terrain known) goes through ``Preprocessor.run``
``--runs`` times after one warm-up run; the result holds the median per stage and of the
total (milliseconds, wall clock). Measured in the same run, the reference: the CSF library
itself (its own filtering, the paper's settings, one thread) on all points of the same
cloud, ``csf_reference_ms``; ``ratio_to_csf_reference`` = ``total_ms / csf_reference_ms``.

Quality: ``ground_error_m`` is the absolute error of the ground elevation the height
normalisation used (z - h) at the band's points against the true terrain, for this
pipeline (``ours``) and for the same normalisation on the reference's ground
(``reference``); ``bev_cosine_to_reference`` is the mean cosine of the BEV density slices to
those of the whole pipeline run with the library cloth on every point.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import time
from typing import Any


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('--points', type=int, default=300_000, help='points in the cloud')
    parser.add_argument('--runs', type=int, default=5, help='timed runs (after one warm-up)')
    parser.add_argument('--seed', type=int, default=0, help='seed of the generated cloud')
    from forestlpr_ros.cli.common import add_config_options

    add_config_options(parser)
    parser.add_argument(
        '--reference-runs',
        type=int,
        default=3,
        help='runs of the CSF-library reference (0 skips it and the quality figures)',
    )


def run(args: argparse.Namespace) -> dict[str, Any]:
    from forestlpr_ros.bench.clouds import forest_scene
    from forestlpr_ros.cli.common import config_from_args
    from forestlpr_ros.preprocessing import Preprocessor

    full_config = config_from_args(args)
    config = full_config.preprocess
    scene = forest_scene(args.points, args.seed)
    points = scene.points
    preprocessor = Preprocessor(config)
    result = preprocessor.run(points)  # warm-up: imports, first-touch allocations
    timings: list[dict[str, float]] = []
    cpu_ms: list[float] = []
    for _ in range(max(args.runs, 1)):
        cpu = time.process_time()
        result = preprocessor.run(points)
        cpu_ms.append((time.process_time() - cpu) * 1000)
        timings.append(result.timings_ms)
    stages = {name: statistics.median(t[name] for t in timings) for name in timings[0]}
    total = stages.pop('total')
    ground_ms = sum(stages[name] for name in ('ground_candidates', 'csf', 'classify'))

    out: dict[str, Any] = {
        'points': int(len(points)),
        'runs': len(timings),
        'stages_ms': {name: round(value, 2) for name, value in stages.items()},
        'total_ms': round(total, 2),
        'total_cpu_ms': round(statistics.median(cpu_ms), 2),
        # Fastest run: what a quiet machine gives when other work shares the cores.
        'total_min_ms': round(min(t['total'] for t in timings), 2),
        'stages_min_ms': {name: round(min(t[name] for t in timings), 2) for name in stages},
        'ground_ms': round(ground_ms, 2),
        'csf_reference_ms': None,
        'ratio_to_csf_reference': None,
        'ground_speedup': None,
        'ground_error_m': None,
        'bev_cosine_to_reference': None,
        'counts': result.counts,
        'cpu_count': os.cpu_count(),
        'load_average_1m': round(os.getloadavg()[0], 2) if hasattr(os, 'getloadavg') else None,
        'config': {
            'ground': config.csf.method,
            'cloth_resolution': config.csf.cloth_resolution,
            'csf_candidates': config.csf.candidates,
            'csf_threads': config.csf.threads,
            'denoise': config.denoise.method,
            'height': config.height.method,
        },
    }
    if args.reference_runs > 0:
        out.update(_reference(scene, result, full_config, args.reference_runs, total, ground_ms))
    return out


def _reference(scene, result, config, runs: int, total_ms: float, ground_ms: float) -> dict:
    """The CSF-library reference's time, and both grounds' errors against the true terrain."""
    import numpy as np

    from forestlpr_ros.bev import bev_slices
    from forestlpr_ros.config import CSFConfig
    from forestlpr_ros.preprocessing import Preprocessor
    from forestlpr_ros.preprocessing.ground import library_ground_mask
    from forestlpr_ros.preprocessing.height import normalise_heights

    paper = dataclasses.replace(CSFConfig(), method='library', candidates='all', threads=1)
    elapsed = []
    for _ in range(runs):
        start = time.perf_counter()
        mask = library_ground_mask(scene.points, paper)
        elapsed.append((time.perf_counter() - start) * 1000)
    reference_ms = statistics.median(elapsed)

    band = result.points
    truth = scene.terrain.height(band[:, 0], band[:, 1])
    ours = np.abs(result.band_z - band[:, 2] - truth)
    raw = np.column_stack([band[:, :2], result.band_z])
    h, valid = normalise_heights(raw, scene.points[mask], config.preprocess.height)
    reference = np.abs(result.band_z[valid] - h[valid] - truth[valid])

    library_run = dataclasses.replace(
        config.preprocess,
        csf=dataclasses.replace(config.preprocess.csf, method='library', candidates='all'),
    )
    slices = bev_slices(band, config.bev)
    reference_slices = bev_slices(Preprocessor(library_run).run(scene.points).points, config.bev)
    return {
        'csf_reference_ms': round(reference_ms, 2),
        'ratio_to_csf_reference': round(total_ms / reference_ms, 4),
        'ground_speedup': round(reference_ms / ground_ms, 2),
        'ground_error_m': {'ours': _spread(ours), 'reference': _spread(reference)},
        'bev_cosine_to_reference': round(_mean_cosine(slices, reference_slices), 4),
    }


def _spread(errors) -> dict[str, float]:
    import numpy as np

    return {
        'median': round(float(np.median(errors)), 4),
        'p90': round(float(np.percentile(errors, 90)), 4),
    }


def _mean_cosine(a, b) -> float:
    """Mean over slices of the cosine between two (S, H, W) stacks of density images."""
    import numpy as np

    a = a.reshape(len(a), -1).astype(np.float64)
    b = b.reshape(len(b), -1).astype(np.float64)
    norms = np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1)
    return float(np.mean(np.sum(a * b, axis=1) / np.maximum(norms, 1e-12)))


def format_result(result: dict[str, Any]) -> str:
    lines = [f'preprocess: {result["points"]} points, median of {result["runs"]} runs']
    for name, value in result['stages_ms'].items():
        lines.append(f'  {name:<18} {value:8.1f} ms')
    lines.append(
        f'  {"total":<18} {result["total_ms"]:8.1f} ms (cpu {result["total_cpu_ms"]:.0f})'
    )
    if result['csf_reference_ms'] is not None:
        error = result['ground_error_m']
        lines.append(
            f'  reference, the CSF library on all {result["points"]} points: '
            f'{result["csf_reference_ms"]:.1f} ms; ours {result["ratio_to_csf_reference"]:.2f}x '
            'of it'
        )
        lines.append(
            f'  ground error at the band (median / p90): ours {error["ours"]["median"]:.3f} / '
            f'{error["ours"]["p90"]:.3f} m, reference {error["reference"]["median"]:.3f} / '
            f"{error['reference']['p90']:.3f} m; BEV cosine to the reference's "
            f'{result["bev_cosine_to_reference"]:.4f}'
        )
    counts = result['counts']
    lines.append('  points: ' + ', '.join(f'{name} {value}' for name, value in counts.items()))
    if result.get('load_average_1m') is not None:
        lines.append(
            f'  machine: {result["cpu_count"]} cpus, load average {result["load_average_1m"]}'
        )
    return '\n'.join(lines)
