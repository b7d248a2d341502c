"""lpr_node end to end: publish-to-result latency, sustained rate and RSS for 300k-point submaps.

A real lpr_node process (the given checkpoint, default the shipped weights) is started on a
private DDS domain on loopback with the package's Fast DDS profile; this process publishes
forest-like 300k-point PointCloud2 submaps (forestlpr_ros.bench.clouds) and listens on the
LIO-SAM topic. Every submap is a revisit of the first place (the same cloud with a fresh
centimetre jitter, stamps 10 s apart, database.exclude_recent_s = 5 s), so each one after the
first yields a loop closure: its arrival is the *result*, and the latency is the time from
``publish()`` to its arrival, through conversion, queue, preprocessing (CSF), BEV, model,
search and verification.

- latency: one submap at a time (the next is published when the previous result arrived
  and the peer below has had the same submap), the first ``--warmup`` results discarded;
  p50 / p95 in ms.
- sustained: ``--burst`` submaps published back to back at ``--burst-rate`` Hz (faster than
  the node can go, so its queue fills and drops the oldest); results per second from the
  first publish to the last result.
- rss_mb: the node process's peak resident memory (VmHWM) in MiB.
- startup_s: from starting the process to its submap subscription being matched (imports,
  model, the measured choice of inference path, database load).

The database is not empty: ``--database-size`` other forest-like submaps (distinct seeds,
stamps before the first place) are described in this process with the same checkpoint and
loaded by the node, as a robot's map of hundreds of places would be. The peer a user would
pick instead, MapClosures (the PyPI library), gets the same submaps in the same order: the
``--database-size`` earlier ones, then the first place and each timed revisit right after
the node's result for it has come back, while the node waits for the next (so the two
never share the cores, and both are timed in the same minutes: a shared machine's speed
drifts by up to 30 % within the hour); ``mapclosures_ms_p50`` is the median of its
per-revisit call.
"""

from __future__ import annotations

import argparse
import math
import os
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from forestlpr_ros.bench.machine import cpu_model
from forestlpr_ros.io.stamps import NS_PER_S

DEFAULT_DOMAIN_ID = 68
BASE_STAMP_NS = 1_700_000_000 * NS_PER_S
STAMP_STEP_NS = 10 * NS_PER_S
#: Pause before the peer's call: the node logs and stores its submap after the result.
PEER_SETTLE_S = 0.05


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('--points', type=int, default=300_000, help='points per submap')
    parser.add_argument('--submaps', type=int, default=20, help='latency samples (after warmup)')
    parser.add_argument('--warmup', type=int, default=2, help='results discarded first')
    parser.add_argument('--burst', type=int, default=20, help='submaps in the sustained phase')
    parser.add_argument(
        '--burst-rate', type=float, default=10.0, help='publish rate of the sustained phase (Hz)'
    )
    parser.add_argument('--checkpoint', help='model checkpoint (default: the shipped weights)')
    parser.add_argument('--domain-id', type=int, default=DEFAULT_DOMAIN_ID, help='ROS_DOMAIN_ID')
    parser.add_argument(
        '--timeout', type=float, default=20.0, help='seconds to wait for one result'
    )
    parser.add_argument('--log', help='write the node log here (default: a temp file)')
    parser.add_argument(
        '--database-size',
        type=int,
        default=200,
        help='earlier submaps both databases hold before the timed revisits',
    )
    parser.add_argument('--no-mapclosures', action='store_true', help='skip the MapClosures peer')


def _peak_rss_mb(pid: int) -> float:
    try:
        for line in Path(f'/proc/{pid}/status').read_text().splitlines():
            if line.startswith('VmHWM:'):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return math.nan


def run(args: argparse.Namespace) -> dict[str, Any]:
    from forestlpr_ros.ros.session import NodeProcess, Spinner, use_ros_environment

    use_ros_environment(args.domain_id)
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.node import Node
    from sensor_msgs.msg import PointCloud2
    from std_msgs.msg import Float64MultiArray

    from forestlpr_ros.bench.clouds import forest_like_cloud
    from forestlpr_ros.errors import ForestLPRError
    from forestlpr_ros.ros import qos
    from forestlpr_ros.ros.pointcloud2 import numpy_to_pointcloud2

    log_path = Path(args.log) if args.log else Path(tempfile.mkdtemp()) / 'lpr_node.log'
    parameters: dict[str, Any] = {
        'database.exclude_recent_s': 5.0,
        'node.queue_size': 2,
        'node.diagnostics_period_s': 1.0,
    }
    if args.checkpoint:
        parameters['node.checkpoint'] = str(Path(args.checkpoint).resolve())
    base = forest_like_cloud(num_points=args.points, seed=0).astype(np.float32)
    rng = np.random.default_rng(1)
    peer = None if args.no_mapclosures else _mapclosures_peer()
    database_size = max(0, int(args.database_size))
    if database_size:
        database_dir = log_path.parent / 'earlier_map'
        _build_earlier_map(database_dir, database_size, args, peer)
        parameters['node.database_path'] = str(database_dir)

    context = rclpy.Context()
    rclpy.init(context=context, domain_id=args.domain_id)
    node_process = NodeProcess(args.domain_id, parameters=parameters, log_path=log_path)
    node = Node('forestlpr_bench_node', context=context)
    results: dict[int, float] = {}
    arrived = threading.Condition()

    def on_result(msg: Float64MultiArray) -> None:
        stamp_ns = int(round(msg.data[0])) * NS_PER_S  # the bench's stamps are whole seconds
        with arrived:
            results.setdefault(stamp_ns, time.monotonic())
            arrived.notify_all()

    node.create_subscription(
        Float64MultiArray, 'loop_closure_detection', on_result, qos.result_qos()
    )
    diagnostics: list[Any] = []
    node.create_subscription(
        DiagnosticArray, '/diagnostics', diagnostics.append, qos.diagnostics_qos()
    )
    load_before = os.getloadavg()[0]
    publisher = node.create_publisher(PointCloud2, 'submap', qos.player_qos('reliable', 5))
    published: dict[int, float] = {}
    counter = [0]
    clouds: dict[int, tuple[int, np.ndarray]] = {}  # stamp -> (index, cloud) for the peer
    peer_ms: list[float] = []

    def publish(keep: bool = False) -> int:
        k = counter[0]
        counter[0] += 1
        stamp_ns = BASE_STAMP_NS + k * STAMP_STEP_NS
        jitter = rng.normal(0.0, 0.01, base.shape).astype(np.float32)
        cloud = base + jitter
        msg = numpy_to_pointcloud2(cloud, stamp_ns=stamp_ns)
        published[stamp_ns] = time.monotonic()
        publisher.publish(msg)
        if keep and peer is not None:  # for the peer's call after the node's result
            clouds[stamp_ns] = (k, cloud)
        return stamp_ns

    def peer_call(stamp_ns: int, timed: bool) -> None:
        """The peer's call on the submap of ``stamp_ns`` (timed or not), the node idle."""
        if peer is None:
            return
        index, cloud = clouds.pop(stamp_ns)
        time.sleep(PEER_SETTLE_S)  # the node's bookkeeping after its result
        start = time.perf_counter()
        peer.add_and_match(database_size + index, cloud)
        if timed:
            peer_ms.append((time.perf_counter() - start) * 1e3)

    def wait_result(stamp_ns: int, timeout_s: float) -> float | None:
        deadline = time.monotonic() + timeout_s
        with arrived:
            while stamp_ns not in results:
                left = deadline - time.monotonic()
                if left <= 0 or not node_process.alive():
                    return None
                arrived.wait(min(left, 0.2))
            return results[stamp_ns]

    latencies: list[float] = []
    missed = 0
    try:
        started = time.monotonic()
        node_process.start()
        with Spinner([node], context=context):
            deadline = time.monotonic() + 120.0
            while publisher.get_subscription_count() == 0:
                if time.monotonic() > deadline or not node_process.alive():
                    raise ForestLPRError(
                        f'lpr_node did not start; log {str(log_path)!r}:\n'
                        + node_process.log_text()[-2000:]
                    )
                time.sleep(0.02)
            startup_s = time.monotonic() - started
            first = publish(keep=True)  # the first place: no closure, fills the database
            time.sleep(3.0)
            peer_call(first, timed=False)
            for k in range(args.warmup + args.submaps):
                stamp = publish(keep=True)
                got = wait_result(stamp, args.timeout)
                if got is None:
                    missed += 1
                elif k >= args.warmup:
                    latencies.append((got - published[stamp]) * 1e3)
                peer_call(stamp, timed=got is not None and k >= args.warmup)
            # sustained: flood, then wait for the queue to drain
            burst_start = time.monotonic()
            burst_stamps = []
            for _ in range(args.burst):
                burst_stamps.append(publish())
                time.sleep(1.0 / args.burst_rate)
            time.sleep(0.5)
            last = burst_start
            quiet_since = time.monotonic()
            seen = 0
            while time.monotonic() - quiet_since < 3.0 and node_process.alive():
                with arrived:
                    now_seen = sum(1 for s in burst_stamps if s in results)
                if now_seen != seen:
                    seen, quiet_since = now_seen, time.monotonic()
                time.sleep(0.1)
            done = [results[s] for s in burst_stamps if s in results]
            if done:
                last = max(done)
            sustained = len(done) / (last - burst_start) if done and last > burst_start else 0.0
            rss = _peak_rss_mb(node_process.pid)
            time.sleep(1.5)  # one more diagnostics message with the final per-stage numbers
            stages = _stage_percentiles(diagnostics, 'p50')
            stages_p95 = _stage_percentiles(diagnostics, 'p95')
    finally:
        node_process.stop()
        node.destroy_node()
        rclpy.try_shutdown(context=context)
    if not latencies:
        raise ForestLPRError(
            f'no loop closure came back from lpr_node; see its log {str(log_path)!r}'
        )
    mapclosures_ms = float(np.median(peer_ms)) if peer_ms else None
    p50 = float(np.percentile(latencies, 50))
    return {
        'latency_ms_p50': round(p50, 1),
        'latency_ms_p95': round(float(np.percentile(latencies, 95)), 1),
        'sustained_hz': round(float(sustained), 2),
        'rss_mb': round(float(rss), 1),
        'points': int(args.points),
        'samples': len(latencies),
        'missed': missed,
        'burst_results': len(done),
        'burst_published': args.burst,
        'stage_ms_p50': stages,
        'stage_ms_p95': stages_p95,
        'startup_s': round(startup_s, 2),
        'database_size': database_size,
        'mapclosures_ms_p50': None if mapclosures_ms is None else round(mapclosures_ms, 1),
        'ratio_to_mapclosures': None if not mapclosures_ms else round(p50 / mapclosures_ms, 3),
        'inference_path': _logged_path(node_process.log_text()),
        'cpu_model': cpu_model(),
        'cpu_count': os.cpu_count(),
        'load_avg_1min': round(max(load_before, os.getloadavg()[0]), 2),
    }


def _mapclosures_peer():
    from forestlpr_ros.evaluation.mapclosures_peer import MapClosuresRun

    return MapClosuresRun()


def _build_earlier_map(directory: Path, size: int, args: argparse.Namespace, peer) -> None:
    """``size`` distinct forest-like submaps described with the node's checkpoint, saved.

    The same submaps go into the MapClosures peer (``peer``), in the same order.
    """
    from forestlpr_ros.bench.clouds import forest_like_cloud
    from forestlpr_ros.loop_closure.detector import LoopClosureDetector
    from forestlpr_ros.model.checkpoint import default_checkpoint_path, load_checkpoint

    loaded = load_checkpoint(args.checkpoint or default_checkpoint_path())
    detector = LoopClosureDetector(loaded.config, checkpoint=loaded)
    first_stamp = BASE_STAMP_NS - (size + 1) * STAMP_STEP_NS
    for k in range(size):
        cloud = forest_like_cloud(num_points=args.points, seed=10_000 + k)
        detector.process(cloud, first_stamp + k * STAMP_STEP_NS)
        if peer is not None:
            peer.add_and_match(k, cloud)
    detector.save_database(directory)


def _logged_path(log: str) -> str | None:
    """The inference path the node logged at start-up ('descriptor path: int8 ...')."""
    for line in log.splitlines():
        if 'inference path' in line:
            return line.split('inference path', 1)[1].strip(' :')[:200]
    return None


def _stage_percentiles(diagnostics: list[Any], which: str = 'p50') -> dict[str, float]:
    """Per-stage ``which`` ('p50' or 'p95', ms) over the node's recent submaps, from its last
    diagnostics."""
    if not diagnostics:
        return {}
    values = {kv.key: kv.value for kv in diagnostics[-1].status[0].values}
    suffix = f'.{which}'
    out = {}
    for key, value in values.items():
        if key.startswith('latency_ms.') and key.endswith(suffix):
            try:
                number = float(value)
            except ValueError:
                continue
            if math.isfinite(number):
                out[key[len('latency_ms.') : -len(suffix)]] = round(number, 1)
    return out


def format_result(result: dict[str, Any]) -> str:
    return (
        f'lpr_node, {result["points"]} points per submap, publish -> loop closure:\n'
        f'  latency p50 {result["latency_ms_p50"]} ms, p95 {result["latency_ms_p95"]} ms '
        f'({result["samples"]} samples, {result["missed"]} missed)\n'
        f'  sustained {result["sustained_hz"]} Hz ({result["burst_results"]} of '
        f'{result["burst_published"]} burst submaps processed; the rest dropped as designed)\n'
        f'  peak RSS {result["rss_mb"]} MiB, start-up {result["startup_s"]} s, database '
        f'{result["database_size"]} earlier submaps\n'
        f'  MapClosures on the same submaps: {result["mapclosures_ms_p50"]} ms p50 per submap '
        f'(ours {result["ratio_to_mapclosures"]}x of it)\n'
        f'  inference path: {result["inference_path"]}; CPU {result["cpu_model"]}\n'
        f'  node stages p50 (ms): {result["stage_ms_p50"]}\n'
        f'  node stages p95 (ms): {result["stage_ms_p95"]}\n'
        f'  {result["cpu_count"]} CPUs, load average {result["load_avg_1min"]}\n'
        f'  targets (cpu preset): p50 <= 0.5 x MapClosures, p95 <= 300 ms, sustained >= 2 Hz, '
        f'RSS <= 1024 MiB'
    )
