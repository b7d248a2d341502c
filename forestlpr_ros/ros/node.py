"""lpr_node: ForestLPR loop-closure detection as a ROS 2 node.

Subscribes ``submap`` (sensor_msgs/PointCloud2, RELIABLE by default) and, when
``node.odom_topic`` is set, ``nav_msgs/Odometry`` (a submap's pose is the odometry pose with
the nearest stamp, within ``node.odom_tolerance_s``; the submap frame is taken to be the
odometry's child frame, so ``world_T_submap`` = the odometry pose). The subscription callback
only converts and validates the cloud, then hands it to a worker thread through a bounded queue:
the executor never waits for the model, and when the detector falls behind the oldest waiting
submap is dropped and counted. The worker runs the ROS-free LoopClosureDetector (the same code
as `forestlpr replay`) in two stages, one submap apart: the worker prepares a submap
(preprocessing, BEV, model, geometry: no database) while a second thread, the matcher,
searches, verifies, stores and publishes the one before, in arrival order.

Publishes (layouts in forestlpr_ros.ros.messages): ``loop_closure_detection``
(std_msgs/Float64MultiArray ``[newer_stamp_s, older_stamp_s]``, LIO-SAM's input; remap it to
``/lio_loop/loop_closure_detection``), ``loop_closures`` (the rich record),
``loop_closure_markers`` (visualization_msgs/MarkerArray) and ``/diagnostics``.
Services: ``~/save_database`` and ``~/reset`` (std_srvs/Trigger).
Parameters: every configuration field under its dotted name (forestlpr_ros.ros.params), plus
``config_file`` (a forestlpr YAML read first). They are all checked before torch and the
model are loaded, so a bad value ends the process within a second or two, with one line.

Sessions: every database entry belongs to a session (the database's run id). A database
loaded from ``node.database_path`` holds earlier sessions and the live submaps form a new
one; a submap stamped more than ``node.session_jump_s`` before the previous one (a bag
played again, a clock reset) starts another. LIO-SAM only knows the keyframes of its own
session, so ``loop_closure_detection`` carries only closures within the current session with
the newer stamp after the older; closures against earlier sessions are in
``loop_closures`` (with both session ids) and counted in the diagnostics.

Saved maps: ``~/reset`` clears the database in memory only; the first save after it keeps
the snapshot on disk as a backup folder (logged), so no reset destroys a map.

Run: ``lpr_node --ros-args --params-file config/lpr_node.yaml`` (or
``ros2 run forestlpr_ros lpr_node`` after colcon build); set
FASTRTPS_DEFAULT_PROFILES_FILE=config/fastdds.xml for large submaps (see the README).
"""

from __future__ import annotations

import collections
import dataclasses
import queue
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import rclpy
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions

from forestlpr_ros import __version__
from forestlpr_ros.config import (
    ForestLPRConfig,
    check_checkpoint_sections,
    checkpoint_section_differences,
    load_config,
    with_checkpoint_sections,
    with_overrides,
)
from forestlpr_ros.errors import BadConfig, BadPointCloud, ForestLPRError
from forestlpr_ros.io.stamps import NS_PER_S
from forestlpr_ros.loop_closure.types import VERIFY_PARTS
from forestlpr_ros.ros import messages, params, qos
from forestlpr_ros.ros.node_config import NodeConfig
from forestlpr_ros.ros.node_plumbing import (
    BoundedQueue,
    LatencyWindow,
    PoseBuffer,
    SubmapItem,
    pose_to_matrix,
    submap_points,
)

STAGES = (
    'preprocess',
    'bev',
    'model',
    'geometry',
    'search',
    'rerank',
    'verify',
    *VERIFY_PARTS,
    'total',
)


# ---------------------------------------------------------------------------------------------
# the node


class LprNode(Node):
    """The loop-closure node; see the module docstring. ``shutdown()`` before destroy_node()
    stops the worker and saves the database."""

    def __init__(
        self, node_name: str = 'lpr_node', *, detector_thread: bool = True, **kwargs: Any
    ) -> None:
        """``detector_thread=False``: no worker thread is started; the caller runs
        :meth:`run_detector` in the thread that built the node (see :func:`main`)."""
        super().__init__(node_name, **kwargs)
        self._lock = threading.Lock()  # guards the detector (worker, services, timers)
        self._counter_lock = threading.Lock()
        self.counters = collections.Counter()
        self.last_bad_reason = ''
        self._latency = LatencyWindow()
        self._positions: dict[int, np.ndarray] = {}  # database id -> world position (3,)
        self._marker_pairs: list[tuple[np.ndarray, np.ndarray, bool]] = []
        self._marker_frame = 'map'
        self._unsaved = False
        self._reset_since_save = False
        self._stopping = threading.Event()

        start = self._check_start_values()
        self.get_logger().info(f'forestlpr_ros {__version__} starting')
        self.config, self.detector = self._configure(*start)
        from forestlpr_ros.model.inference import describe_inference_path

        self.get_logger().info(describe_inference_path(self.detector.extractor))
        node_config = self.config.node
        self._poses = PoseBuffer()
        self._queue = BoundedQueue(node_config.queue_size)

        self._database_path = (
            Path(node_config.database_path) if node_config.database_path else None
        )
        if self._database_path is not None and _holds_database(self._database_path):
            self._load_database(self._database_path)

        self.add_pre_set_parameters_callback(params.as_declared_types)
        self.add_on_set_parameters_callback(self._on_set_parameters)

        self.lio_sam_pub = self.create_publisher(
            messages.Float64MultiArray, 'loop_closure_detection', qos.result_qos()
        )
        self.closures_pub = self.create_publisher(
            messages.Float64MultiArray, 'loop_closures', qos.result_qos()
        )
        self.markers_pub = self.create_publisher(
            messages.MarkerArray, 'loop_closure_markers', qos.latched_qos()
        )
        self.diagnostics_pub = self.create_publisher(
            messages.DiagnosticArray, '/diagnostics', qos.diagnostics_qos()
        )

        from std_srvs.srv import Trigger

        services = MutuallyExclusiveCallbackGroup()
        self.create_service(
            Trigger, '~/save_database', self._on_save_database, callback_group=services
        )
        self.create_service(Trigger, '~/reset', self._on_reset, callback_group=services)

        self._timers_group = MutuallyExclusiveCallbackGroup()
        self.create_timer(
            node_config.diagnostics_period_s,
            self.publish_diagnostics,
            callback_group=self._timers_group,
        )
        self._autosave_timer = None
        self._set_autosave(node_config.autosave_period_s, self._timers_group)

        self._worker: threading.Thread | None = None
        self._detector_running = threading.Event()
        # prepared submaps, one at a time: the worker waits while the matcher is behind
        self._prepared: queue.Queue = queue.Queue(maxsize=1)
        self._matcher = threading.Thread(target=self._run_matcher, name='lpr_matcher', daemon=True)
        self._matcher.start()
        if detector_thread:
            self._worker = threading.Thread(
                target=self.run_detector, name='lpr_detector', daemon=True
            )
            self._worker.start()

        # Subscriptions last: once they exist the node is ready.
        inputs = MutuallyExclusiveCallbackGroup()
        self.odom_sub = None
        if node_config.odom_topic:
            from nav_msgs.msg import Odometry

            self.odom_sub = self.create_subscription(
                Odometry, node_config.odom_topic, self._on_odom, qos.odom_qos(),
                callback_group=inputs,
            )  # fmt: skip
        from sensor_msgs.msg import PointCloud2

        self.submap_sub = self.create_subscription(
            PointCloud2, node_config.submap_topic, self._on_submap, qos.submap_qos(node_config),
            callback_group=inputs,
        )  # fmt: skip
        odom = self.odom_sub.topic_name if self.odom_sub is not None else 'off'
        self.get_logger().info(
            f'ready: {self.submap_sub.topic_name!r} ({node_config.reliability}), '
            f'odom {odom!r}, database '
            f'{str(self._database_path) if self._database_path else "in memory"!r}, '
            f'session {self.detector.run_id}'
        )

    # -- configuration -----------------------------------------------------------------------

    def _check_start_values(self) -> tuple[str, ForestLPRConfig | None, NodeConfig, dict]:
        """Every value given at start checked, before anything slow is imported.

        Types (an integer for a double is that double), choices, ranges and unknown names of
        all parameters, ``config_file``, the checkpoint file's existence, and the whole
        configuration against the checkpoint's stored one (read without torch; where that
        fails, the node section alone, the rest once the model is loaded). Returns
        (config_file, its configuration or None, the node section, the checked values).
        """
        from forestlpr_ros.model.stored_config import default_checkpoint_path, read_stored_config

        given = params.start_values(self)
        config_file = given.get(params.CONFIG_FILE_PARAMETER, '')
        if not isinstance(config_file, str):
            raise BadConfig(f'{params.CONFIG_FILE_PARAMETER} must be a path, got {config_file!r}')
        values = params.checked_start_values(given)
        base = load_config(config_file) if config_file else None
        node_defaults = base.node if base is not None else NodeConfig()
        node_values = {
            name.removeprefix('node.'): value
            for name, value in values.items()
            if name.startswith('node.')
        }
        node_config = with_overrides(node_defaults, node_values)
        if node_config.checkpoint and not Path(node_config.checkpoint).is_file():
            raise BadConfig(f'node.checkpoint {node_config.checkpoint!r}: no such file')
        database_path = Path(node_config.database_path) if node_config.database_path else None
        if database_path is not None and database_path.exists() and not database_path.is_dir():
            raise BadConfig(f'node.database_path {str(database_path)!r} is not a folder')
        trained = read_stored_config(node_config.checkpoint or default_checkpoint_path())
        if trained is not None:
            defaults = _start_defaults(trained, base, node_defaults, node_config.checkpoint)
            check_checkpoint_sections(trained, with_overrides(defaults, values))
        return config_file, base, node_config, values

    def _configure(
        self,
        config_file: str,
        base: ForestLPRConfig | None,
        node_config: NodeConfig,
        values: dict[str, Any],
    ) -> tuple[ForestLPRConfig, Any]:
        """Checked start values -> configuration -> detector.

        Defaults come from the checkpoint, which carries the configuration it was trained and
        tuned with (its BEV and model sections are what the weights expect; its policy
        threshold is the shipped operating point). ``config_file`` (a forestlpr YAML)
        replaces every section but ``bev`` and ``model``; the node section comes from it or
        the built-in defaults. Parameters given at start override field by field. Setting a
        ``bev.*`` or ``model.*`` parameter to a value the checkpoint was not made with is a
        BadConfig, never a silent mismatch.
        """
        from forestlpr_ros.loop_closure.detector import LoopClosureDetector
        from forestlpr_ros.model.checkpoint import default_checkpoint_path, load_checkpoint

        self.declare_parameter(
            params.CONFIG_FILE_PARAMETER,
            config_file,
            ParameterDescriptor(
                description='forestlpr YAML configuration (the CLI schema) read before the '
                'ROS parameters; bev and model always come from the checkpoint (empty: the '
                "checkpoint's configuration)",
                read_only=True,
            ),
            ignore_override=True,
        )
        checkpoint = node_config.checkpoint
        self.declare_parameter(
            'node.checkpoint',
            checkpoint,
            params.parameter_descriptor('node.checkpoint', ''),
            ignore_override=True,
        )
        checkpoint_path = Path(checkpoint) if checkpoint else default_checkpoint_path()
        loaded = load_checkpoint(checkpoint_path)
        trained = loaded.config
        differing = checkpoint_section_differences(trained, base) if base is not None else []
        if differing:
            self.get_logger().warning(
                f'{config_file!r}: its {"/".join(differing)} sections differ from the '
                "checkpoint; the checkpoint's are used"
            )
        node_defaults = base.node if base is not None else NodeConfig()
        defaults = _start_defaults(trained, base, node_defaults, checkpoint)
        params.declare_config_parameters(self, defaults, skip={'node.checkpoint'}, values=values)
        config = params.config_from_parameters(self, defaults)
        detector = LoopClosureDetector(config, checkpoint=loaded)
        self.get_logger().info(
            f'checkpoint {str(checkpoint_path)!r}: model {config.model.variant!r} '
            f'{config.model.embed_dim}x{config.model.depth}, D={detector.dim}, '
            f'input {config.model.image_size}px, threshold {config.policy.distance_threshold}'
        )
        return config, detector

    def _on_set_parameters(self, parameters: list[Any]) -> SetParametersResult:
        try:
            new = params.config_with_parameter_changes(self.config, parameters)
        except ForestLPRError as err:
            return SetParametersResult(successful=False, reason=str(err))
        changed = params.changed_fields(self.config, new)
        if not changed:
            return SetParametersResult(successful=True)
        try:
            with self._lock:
                self.detector.update_config(new)
        except ForestLPRError as err:
            return SetParametersResult(successful=False, reason=str(err))
        self.config = new
        self.get_logger().info(f'parameters changed: {changed!r}')
        if 'node.autosave_period_s' in changed:
            self._set_autosave(new.node.autosave_period_s, self._timers_group)
        return SetParametersResult(successful=True)

    def _set_autosave(self, period_s: float, group: Any) -> None:
        if self._autosave_timer is not None:
            self.destroy_timer(self._autosave_timer)
            self._autosave_timer = None
        if period_s > 0:
            self._autosave_timer = self.create_timer(
                period_s, self._autosave, callback_group=group
            )

    # -- inputs ------------------------------------------------------------------------------

    def _count(self, name: str, amount: int = 1) -> None:
        with self._counter_lock:
            self.counters[name] += amount

    def _reject(self, stamp_ns: int | None, reason: str) -> None:
        self._count('bad_messages')
        self.last_bad_reason = reason
        stamp = f'{stamp_ns / NS_PER_S:.3f} s' if stamp_ns is not None else '?'
        self.get_logger().warning(
            f'skipping submap at {stamp}: {reason} ({self.counters["bad_messages"]} bad so far)',
            throttle_duration_sec=5.0,
        )

    def _on_submap(self, msg: Any) -> None:
        self._count('received')
        stamp_ns = None
        try:
            stamp_ns = messages.time_to_ns(msg.header.stamp)
            points = submap_points(msg, self.config.node.max_points)
        except BadPointCloud as err:
            self._reject(stamp_ns, str(err))
            return
        except Exception as err:  # never let one message take the executor down
            self._reject(stamp_ns, f'unexpected {type(err).__name__}: {err}')
            return
        item = SubmapItem(stamp_ns, points, msg.header.frame_id, time.monotonic())
        dropped = self._queue.put(item)
        if dropped is not None:
            self._count('dropped')
            self.get_logger().warning(
                f'detector behind: dropped submap at {dropped.stamp_ns / NS_PER_S:.3f} s '
                f'({self.counters["dropped"]} dropped so far)',
                throttle_duration_sec=5.0,
            )

    def _on_odom(self, msg: Any) -> None:
        try:
            pose = pose_to_matrix(msg.pose.pose)
        except ValueError as err:
            self._count('bad_odometry')
            self.get_logger().warning(f'skipping odometry: {err}', throttle_duration_sec=5.0)
            return
        if msg.header.frame_id:
            self._marker_frame = msg.header.frame_id
        self._poses.add(messages.time_to_ns(msg.header.stamp), pose)

    # -- the worker --------------------------------------------------------------------------

    def run_detector(self, until: threading.Event | None = None) -> None:
        """Prepare queued submaps until :meth:`shutdown` (or ``until`` is set); the matcher
        thread takes each from there.

        Run it in the thread that built the node: the model's inference path was measured
        there, and torch runs 1.5-2x slower in another thread of the same process (measured:
        bf16 37 ms per submap in the building thread, 65-78 ms in a fresh one).
        """
        self._detector_running.set()
        try:
            while not self._stopping.is_set() and not (until is not None and until.is_set()):
                self._work_one()
        finally:
            self._detector_running.clear()

    def _work_one(self) -> None:
        """Prepare the oldest queued submap and hand it to the matcher (waiting while the
        matcher still has the previous one)."""
        item = self._queue.get(timeout=0.2)
        if item is None:
            return
        prepared = self._guarded(item, self.detector.prepare, item.points)
        if prepared is None:
            return
        while not self._stopping.is_set():
            try:
                self._prepared.put((item, prepared), timeout=0.2)
                return
            except queue.Full:
                continue

    def _run_matcher(self) -> None:
        """The second stage: match, store and publish prepared submaps in arrival order,
        until the node stops and the worker has handed over its last one."""
        while True:
            try:
                item, prepared = self._prepared.get(timeout=0.2)
            except queue.Empty:
                if self._stopping.is_set() and not self._detector_running.is_set():
                    return
                continue
            self._guarded(item, self._process, item, prepared)

    def _guarded(self, item: SubmapItem, work: Any, *args: Any) -> Any:
        """``work(*args)``, or None where it failed on this submap: bad input is counted and
        skipped, anything else logged as an error; the detector outlives any one submap."""
        try:
            return work(*args)
        except ForestLPRError as err:
            self._reject(item.stamp_ns, str(err))
        except Exception as err:
            self._count('errors')
            self.get_logger().error(
                f'detector failed on submap at {item.stamp_ns / NS_PER_S:.3f} s: '
                f'{type(err).__name__}: {err}',
                throttle_duration_sec=5.0,
            )
        return None

    def _process(self, item: SubmapItem, prepared: Any) -> None:
        pose = None
        if self.config.node.odom_topic:
            # Odometry may arrive after the submap; looking it up now gives it the queue time.
            tolerance_ns = int(self.config.node.odom_tolerance_s * NS_PER_S)
            pose = self._poses.nearest(item.stamp_ns, tolerance_ns)
        with self._lock:
            if self._stopping.is_set() and self._queue.closed:
                return
            self._start_session_on_time_jump(item.stamp_ns)
            closures = self.detector.process_prepared(prepared, item.stamp_ns, pose=pose)
            query_id = self._database_size() - 1
            timings = dict(getattr(self.detector, 'last_timings_ms', {}) or {})
            self._unsaved = True
        now = time.monotonic()
        self._count('processed')
        self._latency.add('receive_to_result', (now - item.received) * 1e3)
        for stage, value in timings.items():
            self._latency.add(stage, value)
        if pose is not None:
            self._positions[query_id] = pose[:3, 3].copy()
        if not closures:
            return
        self._count('closures', len(closures))
        for closure in closures:
            for_lio_sam = messages.lio_sam_accepts(closure)
            if for_lio_sam:
                self.lio_sam_pub.publish(messages.lio_sam_message(closure))
                self._count('lio_sam_closures')
            if closure.query_run_id != closure.match_run_id:
                self._count('cross_session_closures')
                target = f'session {closure.match_run_id}, loop_closures only'
            elif not for_lio_sam:
                target = 'not newer than its match, loop_closures only'
            else:
                target = 'same session'
            self.get_logger().info(
                f'loop closure {closure.query_stamp_ns / NS_PER_S:.3f} s -> '
                f'{closure.match_stamp_ns / NS_PER_S:.3f} s (ids {closure.query_id} -> '
                f'{closure.match_id}, distance {closure.distance:.3f}, '
                f'{"verified" if closure.verified else "not verified"}, {target})'
            )
        self.closures_pub.publish(messages.loop_closures_message(closures))
        self._publish_markers(closures)

    def _start_session_on_time_jump(self, stamp_ns: int) -> None:
        """A submap stamped more than ``node.session_jump_s`` before the previous one of the
        session (a bag played again, a clock reset) begins a new session instead of being
        rejected as out of order. Called with the detector locked."""
        previous_ns = self.detector.database.last_stamp_ns(self.detector.run_id)
        jump_ns = int(round(self.config.node.session_jump_s * NS_PER_S))
        if previous_ns is None or stamp_ns >= previous_ns - jump_ns:
            return
        session = self.detector.start_run()
        self._count('sessions_started')
        self.get_logger().warning(
            f'time jumped back {(previous_ns - stamp_ns) / NS_PER_S:.1f} s (submap at '
            f'{stamp_ns / NS_PER_S:.3f} s after one at {previous_ns / NS_PER_S:.3f} s: a bag '
            f'played again or a clock reset): session {session} starts; closures against '
            'earlier sessions go to loop_closures only'
        )

    def _match_position(self, closure: Any) -> np.ndarray | None:
        position = self._positions.get(int(closure.match_id))
        if position is not None:
            return position
        pose_of = getattr(self.detector.database, 'pose', None)
        if callable(pose_of):  # a database loaded from an earlier run keeps its poses
            try:
                pose = pose_of(int(closure.match_id))
            except Exception:
                pose = None
            if pose is not None:
                return np.asarray(pose, dtype=np.float64)[:3, 3]
        return None

    def _publish_markers(self, closures: list[Any]) -> None:
        added = False
        for closure in closures:
            query = self._positions.get(int(closure.query_id))
            match = self._match_position(closure)
            if query is not None and match is not None:
                self._marker_pairs.append((query, match, bool(closure.verified)))
                added = True
        if added:
            frame = self.config.node.marker_frame or self._marker_frame
            self.markers_pub.publish(
                messages.markers_message(
                    self._marker_pairs,
                    list(self._positions.values()),
                    frame_id=frame,
                    stamp=self.get_clock().now().to_msg(),
                )
            )

    # -- state, diagnostics, services --------------------------------------------------------

    def _database_size(self) -> int:
        try:
            return len(self.detector.database)
        except TypeError:
            return int(getattr(self.detector.database, 'size', 0))

    def diagnostics_values(self) -> dict[str, Any]:
        with self._counter_lock:
            counters = dict(self.counters)
        values: dict[str, Any] = {
            'queue_depth': len(self._queue),
            'queue_capacity': self._queue.capacity,
            'received': counters.get('received', 0),
            'processed': counters.get('processed', 0),
            'dropped': counters.get('dropped', 0),
            'bad_messages': counters.get('bad_messages', 0),
            'errors': counters.get('errors', 0),
            'closures': counters.get('closures', 0),
            'lio_sam_closures': counters.get('lio_sam_closures', 0),
            'cross_session_closures': counters.get('cross_session_closures', 0),
            'session': self.detector.run_id,
            'sessions_started': counters.get('sessions_started', 0),
            'database_size': self._database_size(),
            'last_bad_reason': self.last_bad_reason,
        }
        for stage in [*STAGES, 'receive_to_result']:
            values[f'latency_ms.{stage}.p50'] = self._latency.percentile(stage, 50)
            values[f'latency_ms.{stage}.p95'] = self._latency.percentile(stage, 95)
        return values

    def publish_diagnostics(self) -> None:
        values = self.diagnostics_values()
        if not self._detector_running.is_set() and not self._stopping.is_set():
            level, text = 'error', 'detector worker stopped'
        elif values['errors'] or values['dropped'] or values['bad_messages']:
            level = 'warn'
            text = (
                f'{values["dropped"]} dropped, {values["bad_messages"]} bad, '
                f'{values["errors"]} errors'
            )
        else:
            level, text = 'ok', f'{values["processed"]} submaps, {values["closures"]} closures'
        self.diagnostics_pub.publish(
            messages.diagnostics_message(
                stamp=self.get_clock().now().to_msg(),
                name=f'{self.get_name()}: loop closure',
                hardware_id=self.get_fully_qualified_name(),
                level=level,
                message=text,
                values=values,
            )
        )

    def _load_database(self, path: Path) -> None:
        from forestlpr_ros.database.snapshot import backups

        database = self.detector.load_database(path)
        kept = backups(path)
        self.get_logger().info(
            f'loaded database {str(path)!r} ({len(database)} submaps of sessions '
            f'{database.run_ids}); live submaps are session {self.detector.run_id}'
            + (f'; backups: {[str(b) for b in kept]}' if kept else '')
        )

    def save_database(self) -> str:
        """Save to node.database_path (atomic); returns a one-line summary. The first save
        after a reset first keeps the snapshot on disk as a backup folder."""
        from forestlpr_ros.database.snapshot import keep_backup

        if self._database_path is None:
            raise BadConfig('node.database_path is empty: nowhere to save the database')
        with self._lock:
            backup = keep_backup(self._database_path) if self._reset_since_save else None
            self.detector.save_database(self._database_path)
            self._unsaved = False
            self._reset_since_save = False
            size = self._database_size()
        summary = f'saved {size} submaps to {str(self._database_path)!r}'
        if backup is not None:
            summary += f'; the map saved before the reset is kept in {str(backup)!r}'
        return summary

    def _autosave(self) -> None:
        if self._unsaved and self._database_path is not None:
            try:
                self.get_logger().info(self.save_database())
            except (ForestLPRError, OSError) as err:
                self.get_logger().error(f'autosave failed: {err}')

    def _on_save_database(self, request: Any, response: Any) -> Any:
        try:
            response.message = self.save_database()
            response.success = True
        except (ForestLPRError, OSError) as err:
            response.success, response.message = False, str(err)
        return response

    def _on_reset(self, request: Any, response: Any) -> Any:
        dropped = self._queue.clear()
        with self._lock:
            try:  # prepared for the map being cleared
                self._prepared.get_nowait()
                dropped += 1
            except queue.Empty:
                pass
            self.detector.reset()
            self._positions.clear()
            self._marker_pairs.clear()
            self._unsaved = True
            self._reset_since_save = True
        response.success = True
        response.message = f'database cleared in memory ({dropped} queued submaps discarded)'
        if self._database_path is not None:
            response.message += (
                f'; the map saved in {str(self._database_path)!r} is untouched and the next '
                'save keeps it as a backup'
            )
        self.get_logger().info(response.message)
        return response

    def shutdown(self, *, save: bool = True, timeout_s: float = 30.0) -> None:
        """Stop the worker (after the submap in hand) and save the database if it changed."""
        self._stopping.set()
        self._queue.close()
        if self._worker is not None:
            self._worker.join(timeout_s)
        self._matcher.join(timeout_s)
        if save and self._unsaved and self._database_path is not None:
            try:
                summary = self.save_database()
                self.get_logger().info(f'final save: {summary}')
            except (ForestLPRError, OSError) as err:
                self.get_logger().error(f'final database save failed: {err}')


def _start_defaults(
    trained: ForestLPRConfig,
    base: ForestLPRConfig | None,
    node_defaults: NodeConfig,
    checkpoint: str,
) -> ForestLPRConfig:
    """The configuration before the start values: the checkpoint sections from the
    checkpoint, the others from ``config_file`` when given, else from the checkpoint."""
    source = base if base is not None else trained
    node = dataclasses.replace(node_defaults, checkpoint=checkpoint)
    return dataclasses.replace(with_checkpoint_sections(source, trained), node=node)


def _holds_database(path: Path) -> bool:
    """Whether ``path`` has anything to load: an empty or missing folder is a new database."""
    return path.is_dir() and any(path.iterdir())


def main(args: list[str] | None = None) -> None:
    """Console script ``lpr_node``: init, spin a MultiThreadedExecutor, shut down cleanly.

    The executor spins in a background thread and the detector runs in the main thread,
    the one that built the model and measured its inference path (see
    :meth:`LprNode.run_detector`). SIGINT and SIGTERM end both through our own handlers
    rather than rclpy's, so the context is still valid while the node finishes the submap in
    hand, saves the database and logs it (to /rosout too); then the node is destroyed and
    rclpy shut down. Anything wrong with the arguments or parameters ends it with one line
    and exit status 1.
    """
    try:
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    except Exception as err:  # a bad --ros-args (a missing params file, a malformed rule)
        first_line = str(err).strip().splitlines()[0] if str(err).strip() else repr(err)
        print(f'lpr_node: cannot start: {first_line}', file=sys.stderr)
        raise SystemExit(1) from None
    node = None
    failed = False
    stop = threading.Event()

    def on_signal(signum: int, frame: Any) -> None:
        if node is None:  # still loading the model: give up at once
            raise KeyboardInterrupt
        stop.set()

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        node = LprNode(detector_thread=False)
        executor = MultiThreadedExecutor(num_threads=4)
        executor.add_node(node)
        spinner = threading.Thread(
            target=_spin, args=(executor, stop), name='lpr_executor', daemon=True
        )
        spinner.start()
        node.run_detector(until=stop)
        if rclpy.ok():
            node.get_logger().info('shutdown requested')
        stop.set()
        spinner.join(5.0)
    except KeyboardInterrupt:
        pass
    except (ForestLPRError, ParameterException) as err:
        failed = True
        rclpy.logging.get_logger('lpr_node').fatal(f'cannot start: {err}')
    finally:
        if node is not None:
            node.shutdown()
            node.get_logger().info('stopped')
            node.destroy_node()
        rclpy.try_shutdown()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    if failed:
        raise SystemExit(1)


def _spin(executor: MultiThreadedExecutor, stop: threading.Event) -> None:
    """Spin until ``stop``; an external shutdown of the context sets ``stop`` too."""
    try:
        while rclpy.ok() and not stop.is_set():
            executor.spin_once(timeout_sec=0.1)
    except ExternalShutdownException:
        pass
    finally:
        stop.set()


if __name__ == '__main__':
    main()
