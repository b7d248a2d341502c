"""The node's own configuration section (``node.*``): topics, QoS, queue, persistence.

It lives beside the node it configures but imports nothing of ROS, so the core
configuration (forestlpr_ros.config) can hold it as its ``node`` section and one YAML
file, the CLI and the ROS parameters keep one layout.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, Literal

from forestlpr_ros.schema import check_section, live_setting, require, setting


@dataclass
class NodeConfig:
    """ROS-side settings of lpr_node (topics, QoS, queue, persistence, sessions).

    ``session_jump_s``: a submap stamped more than this before the previous one (a bag
    played again, a clock reset) starts a new session instead of being rejected; smaller
    steps back are out-of-order submaps and are rejected.
    """

    WHERE: ClassVar[str] = 'node'

    submap_topic: str = setting(
        'submap', '', 'PointCloud2 submap topic (relative names follow the namespace)'
    )
    odom_topic: str = setting('', '', 'nav_msgs/Odometry topic for submap poses (empty: none)')
    reliability: Literal['reliable', 'best_effort'] = setting(
        'reliable', '', 'submap subscription reliability'
    )
    qos_depth: int = setting(5, '[1, 1e4]', 'submap subscription history depth')
    queue_size: int = setting(
        4, '[1, 1e4]', 'submaps waiting for the detector; when full the oldest is dropped'
    )
    checkpoint: str = setting('', '', 'model checkpoint (empty: the shipped weights)')
    database_path: str = setting(
        '',
        '',
        'place database folder: loaded at start if it exists, saved on autosave, '
        '~/save_database and shutdown (empty: in memory only)',
    )
    autosave_period_s: float = live_setting(
        0.0, '[0, 1e6]', 'save the database every this many seconds (0: never)'
    )
    max_points: int = setting(
        5_000_000, '[1, 1e9]', 'submaps with more points are rejected before conversion'
    )
    odom_tolerance_s: float = live_setting(
        0.5, '[0, 3600]', 'largest stamp difference between a submap and its odometry (s)'
    )
    diagnostics_period_s: float = live_setting(
        1.0, '(0, 3600]', 'period of /diagnostics messages (s)'
    )
    marker_frame: str = setting(
        '', '', 'frame of the markers (empty: the odometry frame, else "map")'
    )
    session_jump_s: float = live_setting(
        5.0,
        '[0, 1e9]',
        'a submap stamped more than this before the previous one starts a new session '
        '(a bag played again, a clock reset) instead of being rejected (s)',
    )

    def __post_init__(self) -> None:
        check_section(self)
        require(
            self.autosave_period_s == 0 or bool(self.database_path),
            f'node.autosave_period_s is {self.autosave_period_s!r} but node.database_path is '
            'empty: set a database folder or autosave_period_s 0',
        )
