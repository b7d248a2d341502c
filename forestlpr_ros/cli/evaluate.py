"""`forestlpr evaluate`: the Wild-Places protocol for ForestLPR and its peers, side by side."""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

from forestlpr_ros.bench.machine import cpu_model
from forestlpr_ros.cli.common import add_config_options, config_from_args, print_json
from forestlpr_ros.model.inference_paths import PATHS

DEFAULT_METHODS = 'forestlpr,scancontext,scancontext_star,mapclosures'

SUMMARY = 'score ForestLPR, Scan Context and MapClosures under the Wild-Places protocol'

EPILOG = """examples:
  forestlpr evaluate --dataset data/wildplaces --sequences V-03,V-04 --out results/eval
  forestlpr evaluate --dataset data/sim --time-window-s 100 --methods forestlpr,scancontext --json
  forestlpr evaluate --dataset data/sim --ablation --checkpoint runs/ablation/ --out results/abl
  forestlpr evaluate --dataset data/sim --ablation --checkpoint paper.pt --checkpoint single.pt
  forestlpr evaluate --dataset data/sim --time-window-s 60 --closures --sessions --no-intra \
    --no-inter --out results/closures --json

Intra-sequence: every submap at least T s after the start queries the submaps at least T s
older (--time-window-s, 600 by default; 100 for short sequences); a revisit has a database
submap within --threshold-m (3 m); R@1 and max F1 over 1000 thresholds. Inter-sequence: every
ordered pair of sequences of one environment, top 25, R@1 and MRR. Methods: forestlpr (the
model of --checkpoint, default the shipped weights), scancontext (max height, raw cloud),
scancontext_star (density of the preprocessed cloud), mapclosures (the PyPI library; slow).
With several checkpoints (or a folder of *.pt, or --ablation) each becomes a row
forestlpr:<variant>; --ablation evaluates only the model variants unless --methods is given.
--closures runs each method's whole loop-closure pipeline online, in time order, as lpr_node
runs it, and scores every published closure: forestlpr (the detector of --checkpoint with its
configuration, --config / --set applied, database.exclude_recent_s = --time-window-s),
scancontext (Scan Context retrieval + the same geometric verification), mapclosures (the
library's own closures and poses). A closure is true when its submaps are closer than
--threshold-m; recall = revisits (a submap with a true match older than the window) that got
a true closure / revisits. --sessions adds, per environment, each sequence after the one
before it (sorted by name) queried against that earlier run's database, as the node does
after loading it. With --closures and both --no-intra and --no-inter only closures run.
Outputs are cached in --cache-dir (default <dataset>/.cache/forestlpr), so re-running a report
is cheap. --out receives report.md, results.json, config.yaml, raw/ and plots/.
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        '--dataset',
        required=True,
        metavar='DIR',
        help='a folder of environments, one environment or one sequence (Wild-Places layout)',
    )
    parser.add_argument('--sequences', metavar='A,B', help='only these (name or env/name)')
    parser.add_argument(
        '--time-window-s',
        type=float,
        default=600.0,
        metavar='T',
        help='intra-sequence time exclusion in seconds (default 600)',
    )
    parser.add_argument(
        '--threshold-m',
        type=float,
        default=3.0,
        metavar='M',
        help='revisit / true-match distance in metres (default 3)',
    )
    parser.add_argument(
        '--checkpoint',
        action='append',
        metavar='FILE',
        help='model checkpoint (repeatable; a folder means its *.pt; default: shipped weights)',
    )
    parser.add_argument(
        '--methods',
        metavar='LIST',
        help=f'comma-separated subset of {DEFAULT_METHODS} (default: all; '
        'with --ablation: forestlpr)',
    )
    parser.add_argument(
        '--precision',
        default='auto',
        choices=('auto', *PATHS),
        help="the model's inference path (default auto: the fastest accurate one on this "
        'CPU, as the node chooses; fp32 for figures comparable across machines)',
    )
    parser.add_argument(
        '--ablation',
        action='store_true',
        help='evaluate model variants (paper Table 4): one row per --checkpoint',
    )
    parser.add_argument(
        '--out', metavar='DIR', help='results folder (default results/evaluate/<time>)'
    )
    parser.add_argument('--cache-dir', metavar='DIR', help='descriptor cache folder')
    parser.add_argument('--no-cache', action='store_true', help='compute everything afresh')
    parser.add_argument('--no-plots', action='store_true', help='skip the PNG plots')
    parser.add_argument('--no-intra', action='store_true', help='skip intra-sequence')
    parser.add_argument('--no-inter', action='store_true', help='skip inter-sequence')
    parser.add_argument(
        '--reference-window',
        action='store_true',
        help="reproduce the Wild-Places script's window off-by-one (see evaluation.metrics)",
    )
    parser.add_argument(
        '--closures',
        action='store_true',
        help="score the closures each method's pipeline publishes online (forestlpr, "
        'scancontext, mapclosures of --methods)',
    )
    parser.add_argument(
        '--sessions',
        action='store_true',
        help='with --closures: also each later sequence of an environment against the '
        'database of the one before it',
    )
    parser.add_argument('--json', action='store_true', help='print the results as one JSON object')
    add_config_options(parser)
    parser.set_defaults(func=run)


def _split(text: str | None) -> list[str]:
    return [item.strip() for item in (text or '').split(',') if item.strip()]


def _default_out() -> Path:
    return Path('results') / 'evaluate' / time.strftime('%Y%m%d-%H%M%S')


def _link_latest(out_dir: Path) -> None:
    latest = out_dir.parent / 'latest'
    try:
        if latest.is_symlink() or not latest.exists():
            if latest.is_symlink():
                latest.unlink()
            latest.symlink_to(out_dir.name)
    except OSError:
        pass


def _closure_evaluation(args, names, infos, checkpoints, cache):
    """The closure pipelines of --methods over the selected sequences (--closures), and the
    inference path of the detector's descriptor."""
    from forestlpr_ros.cli.replay import detector_overrides
    from forestlpr_ros.errors import BadConfig
    from forestlpr_ros.evaluation import harness
    from forestlpr_ros.evaluation.closure_pipelines import (
        CLOSURE_METHODS,
        evaluate_closure_pipelines,
    )
    from forestlpr_ros.io.dataset import load_sequence
    from forestlpr_ros.loop_closure.detector import LoopClosureDetector

    chosen = [n for n in names if n in CLOSURE_METHODS]
    if not chosen:
        raise BadConfig(f'--closures needs one of {list(CLOSURE_METHODS)!r} in --methods')
    overrides = detector_overrides(args)
    overrides.setdefault('database.exclude_recent_s', float(args.time_window_s))
    checkpoint = checkpoints[0] if checkpoints else None
    first = LoopClosureDetector.from_checkpoint(
        checkpoint, overrides=overrides, precision=args.precision
    )

    def detector_factory() -> LoopClosureDetector:
        return LoopClosureDetector(
            first.config, extractor=first.extractor, identity=first.identity
        )

    sequences = {harness.sequence_key(i, infos): load_sequence(i) for i in infos}
    results = evaluate_closure_pipelines(
        sequences,
        chosen,
        detector_factory,
        cache,
        threshold_m=args.threshold_m,
        sessions=args.sessions,
        progress=lambda total, text: harness.progress_bar(total, text, True),
    )
    return results, str(getattr(first.extractor, 'precision', 'unknown'))


def run(args: argparse.Namespace) -> int:
    import dataclasses

    import numpy as np

    from forestlpr_ros.config import save_config
    from forestlpr_ros.errors import BadConfig
    from forestlpr_ros.evaluation import harness
    from forestlpr_ros.evaluation.report import markdown_report
    from forestlpr_ros.io.atomic import atomic_open, atomic_write_text

    logging.basicConfig(level=logging.WARNING, format='%(levelname)s %(name)s: %(message)s')
    config = config_from_args(args)
    names = _split(args.methods) or (['forestlpr'] if args.ablation else _split(DEFAULT_METHODS))
    if args.ablation and 'forestlpr' not in names:
        raise BadConfig('--ablation evaluates model variants: --methods must include forestlpr')
    settings = harness.EvaluationSettings(
        time_window_s=args.time_window_s,
        threshold_m=args.threshold_m,
        reference_window=args.reference_window,
        intra=not args.no_intra,
        inter=not args.no_inter,
    )
    infos = harness.select_sequences(args.dataset, _split(args.sequences))
    checkpoints = harness.resolve_checkpoints(args.checkpoint) if 'forestlpr' in names else []
    methods = harness.build_methods(
        names,
        checkpoints,
        preprocess_config=config.preprocess,
        label_by_variant=args.ablation,
        precision=args.precision,
    )
    out_dir = Path(args.out) if args.out else _default_out()
    out_dir.mkdir(parents=True, exist_ok=True)
    if not args.out:
        _link_latest(out_dir)
    cache_dir = None
    if not args.no_cache:
        cache_dir = (
            Path(args.cache_dir)
            if args.cache_dir
            else harness.default_cache_dir(args.dataset, out_dir)
        )
    messages: list[str] = []

    def say(message: str) -> None:
        messages.append(message)
        print(f'forestlpr evaluate: {message}', file=sys.stderr)

    if args.sessions and not args.closures:
        raise BadConfig('--sessions scores closures: it needs --closures')
    cache = harness.ResultCache(cache_dir)
    only_closures = args.closures and args.no_intra and args.no_inter
    evaluation = None
    if only_closures:
        payload = {'settings': dataclasses.asdict(settings)}
    else:
        evaluation = harness.evaluate(
            infos, methods, settings, cache=cache, progress=True, log=say
        )
        payload = evaluation.payload()
    closure_results = None
    if args.closures:
        closure_results, closure_path = _closure_evaluation(args, names, infos, checkpoints, cache)
        payload.update(closure_results.payload())
        payload['closures_inference_path'] = closure_path
    payload['dataset'] = str(args.dataset)
    payload['checkpoints'] = [str(p) for p in checkpoints]
    payload['inference_paths'] = {
        method.name: method.extractor.precision
        for method in methods
        if getattr(method, 'extractor', None) is not None
    }
    payload['cpu_model'] = cpu_model()
    payload['cache_dir'] = str(cache_dir) if cache_dir else None
    payload['warnings'] = messages
    report = markdown_report(payload)

    atomic_write_text(out_dir / 'report.md', report)
    atomic_write_text(out_dir / 'results.json', json.dumps(payload, indent=1))
    save_config(config, out_dir / 'config.yaml')
    for method, rows in (evaluation.intra if evaluation else {}).items():
        for seq, m in rows.items():
            target = out_dir / 'raw' / method.replace(':', '_') / f'{seq.replace("/", "_")}.npz'
            with atomic_open(target) as handle:
                np.savez(
                    handle,
                    query_index=m.query_index,
                    top1_index=m.top1_index,
                    top1_distance=m.top1_distance,
                    top1_geo_m=m.top1_geo_m,
                    is_revisit=m.is_revisit,
                    correct=m.correct,
                )
    if not args.no_plots:
        from forestlpr_ros.evaluation.plots import write_closure_plots, write_plots

        if evaluation is not None:
            write_plots(evaluation, out_dir / 'plots')
        if closure_results is not None:
            write_closure_plots(closure_results, out_dir / 'plots')

    if args.json:
        print_json(payload)
    else:
        print(report)
        print(f'written to {out_dir}')
    return 0
