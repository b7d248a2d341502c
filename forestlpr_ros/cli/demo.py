"""`forestlpr demo --out DIR`: the whole system end to end on a simulated forest.

1. simulate a small forest sequence whose route revisits its places (laps forward, forward,
   reverse) and write it as a rosbag2 (/submap PointCloud2 + /odom ground truth);
2. start ``lpr_node`` with the shipped weights as a real process, on a private DDS domain on
   loopback with the package's Fast DDS profile;
3. play the bag into it over DDS (``forestlpr play``'s player) and print each loop closure
   as it arrives on ``loop_closures``, checked against the ground truth;
4. stop the node with SIGINT (it saves its database), score every closure against ground
   truth and plot the trajectory with the closures.

Everything lands in DIR: forest_bag/, ground_truth.csv, closures.csv, loop_closures.png,
bev_slices.png (the first submap's BEV slices), database/, lpr_node.log, summary.json.
Each run starts from an empty database (the last run's is kept as database.previous/: loaded,
it would turn the sequence into a second session of itself). ``--bev-only`` keeps the
stage-1 demo: one generated submap's BEV slices.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import threading
import time
from pathlib import Path
from typing import Any

from forestlpr_ros.io.stamps import NS_PER_S

SUMMARY = 'simulate a forest, run lpr_node on it over DDS, score and plot the closures'

EPILOG = """examples:
  forestlpr demo --out results/demo
  forestlpr demo --out /tmp/demo --submaps 45 --preset karawatha --rate 8
  forestlpr demo --out results/demo --bev-only      (one submap's BEV slices, no ROS)
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('--out', default='results/demo', metavar='DIR', help='output folder')
    parser.add_argument('--preset', default='anymal', help='simulator preset (default anymal)')
    parser.add_argument('--seed', type=int, default=3, help='simulator seed')
    parser.add_argument('--submaps', type=int, default=36, help='submaps to simulate')
    parser.add_argument(
        '--spacing', type=float, default=5.0, help='metres between keyframes (default 5)'
    )
    parser.add_argument(
        '--extent', type=float, default=20.0, help='smallest route extent in metres'
    )
    parser.add_argument(
        '--exclude-recent-s',
        type=float,
        default=30.0,
        help='database.exclude_recent_s of the node: only older submaps match (default 30)',
    )
    parser.add_argument(
        '--rate', type=float, default=10.0, help='bag playback speed factor (default 10)'
    )
    parser.add_argument('--checkpoint', help='model checkpoint (default: the shipped weights)')
    parser.add_argument('--domain-id', type=int, default=69, help='ROS_DOMAIN_ID (default 69)')
    parser.add_argument(
        '--timeout', type=float, default=600.0, help='give up after this many seconds'
    )
    parser.add_argument(
        '--bev-only',
        action='store_true',
        help='stage 1 only: preprocess one generated submap and write its BEV slices',
    )
    parser.add_argument(
        '--points', type=int, default=300_000, help='points of the --bev-only submap'
    )
    parser.set_defaults(func=run)


def write_bev_stage(out: Path, num_points: int, seed: int) -> Path:
    """Generate, preprocess, write ``out/bev_slices.png``; return its path."""
    from forestlpr_ros.bench.clouds import forest_like_cloud
    from forestlpr_ros.config import ForestLPRConfig

    points = forest_like_cloud(num_points, seed)
    return write_bev_picture(out, points, ForestLPRConfig(), title=f'forest-like submap (seed '
                             f'{seed})', save_config_too=True)  # fmt: skip


def write_bev_picture(
    out: Path, points: Any, config: Any, *, title: str, save_config_too: bool = False
) -> Path:
    """Preprocess ``points`` with ``config`` and write ``out/bev_slices.png``."""
    from forestlpr_ros.bev.plot import save_slices_png
    from forestlpr_ros.config import save_config
    from forestlpr_ros.frontend import Frontend

    out.mkdir(parents=True, exist_ok=True)
    if save_config_too:
        save_config(config, out / 'config.yaml')
    seen = Frontend(config).run(points)
    result, slices = seen.result, seen.slices
    path = out / 'bev_slices.png'
    title = (
        f'{title}: {len(points)} points, {len(result.ground)} ground, '
        f'{len(result.points)} in {config.preprocess.h_min:g}-{config.preprocess.h_max:g} m, '
        f'preprocessing {result.timings_ms["total"]:.0f} ms'
    )
    save_slices_png(slices, path, config.bev, title=title)
    return path


def _say(text: str) -> None:
    print(text, flush=True)


def simulate(args: argparse.Namespace, out: Path) -> tuple[Path, Any, Any, Any]:
    """Simulate the sequence, write the bag and the ground truth; returns (bag, stamps (N,)
    int64 ns, poses (N, 4, 4) world_T_submap, the first submap's points (M, 3))."""
    import numpy as np

    from forestlpr_ros.config import with_overrides
    from forestlpr_ros.io.bag import write_sequence_bag
    from forestlpr_ros.io.poses import write_poses_csv
    from forestlpr_ros.sim.config import preset
    from forestlpr_ros.sim.dataset import simulate_sequence

    config = with_overrides(
        preset(args.preset),
        {'submap.keyframe_spacing_m': args.spacing, 'route.min_extent_m': args.extent},
    )
    tty = sys.stdout.isatty()
    submaps = []
    for submap in simulate_sequence(config, seed=args.seed, submaps=args.submaps):
        submaps.append(submap)
        if tty:
            print(f'\r  simulated {len(submaps)}/{args.submaps} submaps', end='', flush=True)
        elif len(submaps) % 10 == 0 or len(submaps) == args.submaps:
            print(f'  simulated {len(submaps)}/{args.submaps} submaps', flush=True)
    if tty:
        print(flush=True)
    stamps = np.array([s.stamp_ns for s in submaps], dtype=np.int64)
    poses = np.stack([s.pose for s in submaps])
    bag = write_sequence_bag(
        out / 'forest_bag', stamps, (s.points for s in submaps), poses, overwrite=True
    )
    write_poses_csv(out / 'ground_truth.csv', stamps, poses)
    return bag, stamps, poses, submaps[0].points


def run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    if args.bev_only:
        path = write_bev_stage(out, args.points, args.seed)
        print(f'wrote {path}')
        return 0

    from forestlpr_ros.ros.session import NodeProcess, use_ros_environment

    use_ros_environment(args.domain_id)
    import numpy as np
    import rclpy
    from rclpy.node import Node
    from sensor_msgs.msg import PointCloud2
    from std_msgs.msg import Float64MultiArray

    from forestlpr_ros.config import flatten
    from forestlpr_ros.errors import BadCheckpoint, ForestLPRError
    from forestlpr_ros.evaluation.closure_plots import plot_trajectory
    from forestlpr_ros.evaluation.closures import evaluate_closures
    from forestlpr_ros.loop_closure.replay import write_closures_csv
    from forestlpr_ros.model.checkpoint import default_checkpoint_path, load_checkpoint
    from forestlpr_ros.ros import qos
    from forestlpr_ros.ros.messages import decode_loop_closures
    from forestlpr_ros.ros.player import play_bag
    from forestlpr_ros.ros.session import Spinner, create_listener, latest_diagnostics

    started = time.monotonic()
    out.mkdir(parents=True, exist_ok=True)
    checkpoint = Path(args.checkpoint) if args.checkpoint else default_checkpoint_path()
    if not checkpoint.is_file():
        raise BadCheckpoint(
            f'no model checkpoint at {str(checkpoint)!r} (the shipped weights); '
            'train one with `forestlpr train` or pass --checkpoint'
        )
    loaded = load_checkpoint(checkpoint)
    model_config = loaded.config
    del loaded
    database = out / 'database'
    if database.exists():
        import shutil

        previous = out / 'database.previous'
        shutil.rmtree(previous, ignore_errors=True)
        database.rename(previous)
        _say(f"  the last run's database is kept as {previous}; this run starts empty")

    # Start the node first: it loads the model while the forest is simulated.
    node_process = NodeProcess(
        args.domain_id,
        parameters={
            'node.checkpoint': str(checkpoint.resolve()),
            'node.odom_topic': 'odom',
            'node.queue_size': 256,  # the demo wants every submap, not the newest
            'node.qos_depth': 64,
            'node.database_path': str(database.resolve()),
            'node.diagnostics_period_s': 0.5,
            'database.exclude_recent_s': float(args.exclude_recent_s),
        },
        log_path=out / 'lpr_node.log',
    )
    _say(f'[1/5] starting lpr_node (log {out / "lpr_node.log"}, ROS_DOMAIN_ID {args.domain_id})')
    node_process.start()
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=args.domain_id)
    node = Node('forestlpr_demo', context=context)
    try:
        _say(
            f'[2/5] simulating {args.submaps} submaps of the {args.preset!r} forest '
            f'(seed {args.seed}, a keyframe every {args.spacing:g} m)'
        )
        t = time.monotonic()
        bag, stamps, poses, first_points = simulate(args, out)
        xy = poses[:, :2, 3]
        index_of = {int(s): i for i, s in enumerate(stamps)}
        _say(f'  bag {bag} ({time.monotonic() - t:.1f} s)')
        write_bev_picture(out, first_points, model_config, title='first simulated submap')

        arrived: list[Any] = []
        lock = threading.Lock()

        def on_closures(msg: Any) -> None:
            for record in decode_loop_closures(msg):
                q = index_of.get(record.query_stamp_ns)
                m = index_of.get(record.match_stamp_ns)
                gap = (
                    float(np.linalg.norm(xy[q] - xy[m]))
                    if q is not None and m is not None
                    else math.nan
                )
                verdict = 'TRUE ' if gap < 3.0 else 'FALSE'
                with lock:
                    arrived.append(record)
                _say(
                    f'  loop closure #{len(arrived)}: submap {q} '
                    f'(t={(record.query_stamp_ns - stamps[0]) / NS_PER_S:6.1f} s) -> submap {m} '
                    f'(t={(record.match_stamp_ns - stamps[0]) / NS_PER_S:6.1f} s)  distance '
                    f'{record.distance:.3f}  {"verified" if record.verified else "unverified"}'
                    f'  | ground truth {gap:5.2f} m apart: {verdict}'
                )

        state = create_listener(node)

        node.create_subscription(Float64MultiArray, 'loop_closures', on_closures,
                                 qos.result_qos())  # fmt: skip
        with Spinner([node], context=context):
            _say('[3/5] waiting for lpr_node to subscribe')
            probe = node.create_publisher(PointCloud2, 'submap', qos.player_qos())
            deadline = time.monotonic() + 180.0
            while probe.get_subscription_count() == 0:
                if not node_process.alive() or time.monotonic() > deadline:
                    raise ForestLPRError(
                        'lpr_node did not come up; its log:\n' + node_process.log_text()[-3000:]
                    )
                time.sleep(0.1)
            node.destroy_publisher(probe)
            _say(f'[4/5] playing the bag into lpr_node over DDS at {args.rate:g}x')
            stats = play_bag(node, bag, rate=args.rate, wait_for_subscribers_s=30.0)
            _say(
                f'  published {stats.published.get("/submap", 0)} submaps in '
                f'{stats.duration_s:.1f} s; waiting for lpr_node to finish'
            )

            def finished() -> bool:
                values = latest_diagnostics(state)
                done = sum(int(values.get(k, 0)) for k in ('processed', 'bad_messages',
                                                           'dropped', 'errors'))  # fmt: skip
                return done >= len(stamps)

            deadline = started + args.timeout
            while not finished():
                if not node_process.alive() or time.monotonic() > deadline:
                    raise ForestLPRError(
                        'lpr_node did not finish the bag; its log:\n'
                        + node_process.log_text()[-3000:]
                    )
                time.sleep(0.2)
            time.sleep(0.5)  # the last record is published before the count moves
            diagnostics = latest_diagnostics(state)
    finally:
        code = node_process.stop()
        node.destroy_node()
        rclpy.try_shutdown(context=context)
    _say(f'[5/5] lpr_node stopped (exit code {code}); scoring against ground truth')
    with lock:
        records = list(arrived)
    evaluation = evaluate_closures(
        stamps, poses, records, exclude_recent_s=float(args.exclude_recent_s)
    )
    csv_path = write_closures_csv(out / 'closures.csv', records)
    plot_path = plot_trajectory(
        out / 'loop_closures.png',
        stamps,
        poses,
        records,
        evaluation,
        title=f'demo ({args.preset}, {len(stamps)} submaps)',
    )
    summary = {
        **evaluation.summary(),
        'lio_sam_messages': len(state.lio_sam),
        'node_latency_ms_p50': _float(diagnostics.get('latency_ms.total.p50')),
        'node_latency_ms_p95': _float(diagnostics.get('latency_ms.total.p95')),
        'dropped': int(diagnostics.get('dropped', 0)),
        'bad_messages': int(diagnostics.get('bad_messages', 0)),
        'checkpoint': str(checkpoint),
        'wall_s': round(time.monotonic() - started, 1),
        'plot': str(plot_path),
        'csv': str(csv_path),
        'settings': {k: v for k, v in flatten(model_config).items() if k.startswith('policy.')},
    }
    (out / 'summary.json').write_text(json.dumps(summary, indent=1) + '\n')
    _say(
        f'summary: {evaluation.num_closures} loop closures, {evaluation.true_closures} true, '
        f'{evaluation.false_closures} false (precision {_pct(evaluation.precision)}); '
        f'{evaluation.found_revisits} of {evaluation.num_revisits} revisits found '
        f'(recall {_pct(evaluation.recall)}); node p50 '
        f'{summary["node_latency_ms_p50"]} ms per submap; {summary["wall_s"]} s in all'
    )
    _say(f'plot: {plot_path}')
    _say(f'closures: {csv_path}; summary: {out / "summary.json"}')
    return 0


def _float(value: Any) -> float | None:
    try:
        number = float(value)
    except (TypeError, ValueError):
        return None
    return None if math.isnan(number) else round(number, 1)


def _pct(value: float) -> str:
    return 'n/a' if not math.isfinite(value) else f'{100 * value:.1f}%'
