"""A local ROS 2 session for the demo, the benchmark and the tests: the DDS environment,
lpr_node as a real subprocess, and a listener that collects what the node publishes.

The environment keeps DDS on this machine and out of other sessions' way: its own
ROS_DOMAIN_ID, ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST, rmw_fastrtps_cpp, and the package's
Fast DDS profile (config/fastdds.xml: a 16 MB shared-memory segment and loopback UDP with
4 MB buffers, without which large submaps are not delivered; docs/design.md §4). The variables must
be set before ``rclpy.init`` in this process, and are passed to the node's process.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from forestlpr_ros.errors import BadConfig


def fastdds_profile() -> Path | None:
    """The package's Fast DDS profile: the source tree's config/, else the installed share/."""
    here = Path(__file__).resolve()
    candidates = [
        here.parents[2] / 'config' / 'fastdds.xml',
        Path(sys.prefix) / 'share' / 'forestlpr_ros' / 'config' / 'fastdds.xml',
    ]
    return next((path for path in candidates if path.is_file()), None)


def ros_environment(domain_id: int, base: Mapping[str, str] | None = None) -> dict[str, str]:
    """``base`` (default os.environ) with the local-DDS variables for ``domain_id``."""
    if not 0 <= int(domain_id) <= 232:
        raise BadConfig(f'ROS_DOMAIN_ID must be in [0, 232], got {domain_id!r}')
    env = dict(os.environ if base is None else base)
    env['ROS_DOMAIN_ID'] = str(int(domain_id))
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env.setdefault('RMW_IMPLEMENTATION', 'rmw_fastrtps_cpp')
    profile = fastdds_profile()
    if profile is not None and not env.get('FASTRTPS_DEFAULT_PROFILES_FILE'):
        env['FASTRTPS_DEFAULT_PROFILES_FILE'] = str(profile)
    env.setdefault('PYTHONUNBUFFERED', '1')
    return env


def use_ros_environment(domain_id: int) -> dict[str, str]:
    """Set the local-DDS variables in this process (call before rclpy.init)."""
    env = ros_environment(domain_id)
    for key in (
        'ROS_DOMAIN_ID',
        'ROS_AUTOMATIC_DISCOVERY_RANGE',
        'RMW_IMPLEMENTATION',
        'FASTRTPS_DEFAULT_PROFILES_FILE',
    ):
        if key in env:
            os.environ[key] = env[key]
    return env


def _param_text(value: Any) -> str:
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, str):
        return value if value else "''"
    if isinstance(value, (list, tuple)):
        return '[' + ','.join(_param_text(v) for v in value) + ']'
    return repr(value)


class NodeProcess:
    """lpr_node in its own process (the venv's python ``-m forestlpr_ros.ros.node``).

    ``parameters`` become ``-p name:=value``; ``params_file`` is passed with --params-file;
    ``remaps`` are ``from:=to``. Output goes to ``log_path`` (or is discarded).
    """

    def __init__(
        self,
        domain_id: int,
        *,
        parameters: Mapping[str, Any] | None = None,
        params_file: str | Path | None = None,
        remaps: Mapping[str, str] | None = None,
        node_name: str | None = None,
        log_path: str | Path | None = None,
        python: str | None = None,
    ) -> None:
        self.env = ros_environment(domain_id)
        self.command = [python or sys.executable, '-m', 'forestlpr_ros.ros.node', '--ros-args']
        if node_name:
            self.command += ['-r', f'__node:={node_name}']
        for source, target in (remaps or {}).items():
            self.command += ['-r', f'{source}:={target}']
        if params_file:
            self.command += ['--params-file', str(params_file)]
        for name, value in (parameters or {}).items():
            self.command += ['-p', f'{name}:={_param_text(value)}']
        self.log_path = Path(log_path) if log_path else None
        self.process: subprocess.Popen | None = None
        self._log_handle = None

    def start(self) -> NodeProcess:
        if self.log_path is not None:
            self.log_path.parent.mkdir(parents=True, exist_ok=True)
            self._log_handle = open(self.log_path, 'wb')
            output = self._log_handle
        else:
            output = subprocess.DEVNULL
        self.process = subprocess.Popen(
            self.command, env=self.env, stdout=output, stderr=subprocess.STDOUT
        )
        return self

    @property
    def pid(self) -> int | None:
        return None if self.process is None else self.process.pid

    def alive(self) -> bool:
        return self.process is not None and self.process.poll() is None

    def stop(self, sig: int = signal.SIGINT, timeout_s: float = 30.0) -> int | None:
        """Send ``sig`` and wait; kill it after ``timeout_s``. Returns the exit code."""
        if self.process is None:
            return None
        if self.process.poll() is None:
            self.process.send_signal(sig)
            try:
                self.process.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(10)
        if self._log_handle is not None:
            self._log_handle.close()
            self._log_handle = None
        return self.process.returncode

    def log_text(self) -> str:
        if self.log_path is None or not self.log_path.exists():
            return ''
        return self.log_path.read_text(errors='replace')

    def __enter__(self) -> NodeProcess:
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.stop()


@dataclass
class Received:
    """One message seen by the listener: the message and when it arrived (monotonic s)."""

    msg: Any
    at: float


@dataclass
class ListenerState:
    lio_sam: list[Received] = field(default_factory=list)
    closures: list[Received] = field(default_factory=list)
    diagnostics: list[Received] = field(default_factory=list)


def create_listener(node: Any, *, namespace: str = '', on_lio_sam: Callable | None = None):
    """Subscribe ``node`` (an rclpy Node) to lpr_node's outputs; returns a ListenerState that
    fills up while ``node`` is spun. Topic names are resolved under ``namespace``."""
    from diagnostic_msgs.msg import DiagnosticArray
    from std_msgs.msg import Float64MultiArray

    from forestlpr_ros.ros import qos

    state = ListenerState()
    lock = threading.Lock()
    prefix = namespace.rstrip('/') + '/' if namespace else ''

    def keep(bucket: list, callback: Callable | None = None) -> Callable:
        def handler(msg: Any) -> None:
            with lock:
                bucket.append(Received(msg, time.monotonic()))
            if callback is not None:
                callback(msg)

        return handler

    node.create_subscription(
        Float64MultiArray, f'{prefix}loop_closure_detection',
        keep(state.lio_sam, on_lio_sam), qos.result_qos(),
    )  # fmt: skip
    node.create_subscription(
        Float64MultiArray, f'{prefix}loop_closures', keep(state.closures), qos.result_qos()
    )
    node.create_subscription(
        DiagnosticArray, '/diagnostics', keep(state.diagnostics), qos.diagnostics_qos()
    )
    return state


def latest_diagnostics(state: ListenerState, name_prefix: str = 'lpr_node') -> dict[str, str]:
    """Key/values of the newest lpr_node diagnostics status seen ({} if none)."""
    for received in reversed(state.diagnostics):
        for status in received.msg.status:
            if status.name.startswith(name_prefix):
                return {kv.key: kv.value for kv in status.values}
    return {}


def wait_until(
    condition: Callable[[], bool],
    timeout_s: float,
    *,
    interval_s: float = 0.05,
    alive: Callable[[], bool] | None = None,
) -> bool:
    """Poll ``condition`` until true (True) or ``timeout_s`` passes or ``alive`` turns false
    (False). The caller spins its executor in another thread."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        if alive is not None and not alive():
            return bool(condition())
        time.sleep(interval_s)
    return bool(condition())


class Spinner:
    """Spin an rclpy executor with the given nodes in a background thread."""

    def __init__(self, nodes: Sequence[Any], *, context: Any = None) -> None:
        from rclpy.executors import SingleThreadedExecutor

        self.executor = SingleThreadedExecutor(context=context)
        for node in nodes:
            self.executor.add_node(node)
        self._thread = threading.Thread(target=self._spin, name='spinner', daemon=True)
        self._stop = threading.Event()

    def _spin(self) -> None:
        while not self._stop.is_set():
            try:
                self.executor.spin_once(timeout_sec=0.05)
            except Exception:  # context shut down under us: stop quietly
                if self._stop.is_set():
                    return
                time.sleep(0.05)

    def __enter__(self) -> Spinner:
        self._thread.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self._stop.set()
        self._thread.join(5.0)
        self.executor.shutdown(timeout_sec=1.0)


class Participant:
    """This process's side of a local session: the DDS environment of ``domain_id`` set in
    this process (restored by :meth:`close`), its own rclpy context and node, spun in a
    thread and listening to lpr_node's outputs (``state``). Subclasses add publishers and
    subscriptions in :meth:`setup`, which runs before the spinning starts."""

    def __init__(self, domain_id: int, node_name: str) -> None:
        import rclpy
        from rclpy.node import Node

        self._saved_env = dict(os.environ)
        use_ros_environment(domain_id)
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain_id)
        self.node = Node(node_name, context=self.context)
        self.state = create_listener(self.node)
        self.setup()
        self._spinner = Spinner([self.node], context=self.context).__enter__()

    def setup(self) -> None:
        """Publishers and subscriptions beyond the listener's (none here)."""

    def diagnostics(self) -> dict[str, str]:
        return latest_diagnostics(self.state)

    def call_trigger(self, service: str, timeout_s: float = 30.0) -> Any:
        """Call a std_srvs/Trigger service; its response, or None after ``timeout_s``."""
        from std_srvs.srv import Trigger

        client = self.node.create_client(Trigger, service)
        try:
            if not client.wait_for_service(timeout_sec=timeout_s):
                return None
            future = client.call_async(Trigger.Request())
            wait_until(future.done, timeout_s)
            return future.result()
        finally:
            self.node.destroy_client(client)

    def close(self) -> None:
        import rclpy

        self._spinner.__exit__(None, None, None)
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)
        os.environ.clear()
        os.environ.update(self._saved_env)
