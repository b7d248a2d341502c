"""The node's own configuration section (``node.*``): topics, QoS, queue, persistence.

It lives beside the node it configures but imports nothing of ROS, so the core
configuration (forestlpr_ros.config) can hold it as its ``node`` section and one YAML
file, the CLI and the ROS parameters keep one layout.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, Literal

from forestlpr_ros.schema import check_section, require, setting


@dataclass
class NodeConfig:
    """ROS-side settings of lpr_node (topics, QoS, queue, persistence, sessions).

    ``session_jump_s``: a submap stamped more than this before the previous one (a bag
    played again, a clock reset) starts a new session instead of being rejected; smaller
    steps back are out-of-order submaps and are rejected.
    """

    WHERE: ClassVar[str] = 'node'

    submap_topic: str = setting(
        'submap', doc='PointCloud2 submap topic (relative names follow the namespace)'
    )
    odom_topic: str = setting('', doc='nav_msgs/Odometry topic for submap poses (empty: none)')
    reliability: Literal['reliable', 'best_effort'] = setting(
        'reliable', doc='submap subscription reliability'
    )
    qos_depth: int = setting(5, ge=1, le=10_000, doc='submap subscription history depth')
    queue_size: int = setting(
        4, ge=1, le=10_000, doc='submaps waiting for the detector; when full the oldest is dropped'
    )
    checkpoint: str = setting('', doc='model checkpoint (empty: the shipped weights)')
    database_path: str = setting(
        '',
        doc='place database folder: loaded at start if it exists, saved on autosave, '
        '~/save_database and shutdown (empty: in memory only)',
    )
    autosave_period_s: float = setting(
        0.0, ge=0.0, le=1e6, live=True, doc='save the database every this many seconds (0: never)'
    )
    max_points: int = setting(
        5_000_000, ge=1, le=1_000_000_000,
        doc='submaps with more points are rejected before conversion',
    )  # fmt: skip
    odom_tolerance_s: float = setting(
        0.5, ge=0.0, le=3600.0, live=True,
        doc='largest stamp difference between a submap and its odometry (s)',
    )  # fmt: skip
    diagnostics_period_s: float = setting(
        1.0, gt=0, le=3600.0, live=True, doc='period of /diagnostics messages (s)'
    )
    marker_frame: str = setting(
        '', doc='frame of the markers (empty: the odometry frame, else "map")'
    )
    session_jump_s: float = setting(
        5.0, ge=0.0, le=1e9, live=True,
        doc='a submap stamped more than this before the previous one starts a new session '
        '(a bag played again, a clock reset) instead of being rejected (s)',
    )  # fmt: skip

    def __post_init__(self) -> None:
        check_section(self)
        require(
            self.autosave_period_s == 0 or bool(self.database_path),
            f'node.autosave_period_s is {self.autosave_period_s!r} but node.database_path is '
            'empty: set a database folder or autosave_period_s 0',
        )
