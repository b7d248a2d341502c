"""`forestlpr play BAG`: publish a bag's messages on their topics (no `ros2 bag play` needed).

Publish every message of a rosbag2 on its topic with its real message type (raw CDR from the
bag), paced by the bag timestamps. For machines without `ros2 bag play`; RELIABLE publishers
so large submaps arrive.
"""

from __future__ import annotations

import argparse
import sys

SUMMARY = 'publish a rosbag2 (MCAP or sqlite3) on its topics'

EPILOG = """examples:
  forestlpr play results/demo/forest.bag
  forestlpr play forest.bag --rate 4 --topics /submap /odom --wait 10
  forestlpr play forest.bag --clock --remap /submap:=/robot/submap /odom:=/robot/odom --loop

The same with ros2 bag on a full ROS install:
  ros2 bag play forest.bag --rate 4 --clock --remap /submap:=/robot/submap --loop

--clock publishes /clock from the bag's time (as `ros2 bag play --clock`), for nodes started
with use_sim_time:=true, whose timers (diagnostics, autosave) otherwise never fire.

For clouds larger than ~1 MB set FASTRTPS_DEFAULT_PROFILES_FILE=config/fastdds.xml in both
this shell and the subscriber's (`make` exports it).
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('bag', metavar='BAG', help='rosbag2 folder (or its .mcap / .db3 file)')
    parser.add_argument(
        '-r', '--rate', type=float, default=1.0, help='playback speed factor (default: 1.0)'
    )
    parser.add_argument('--topics', nargs='+', metavar='TOPIC', help='only these topics')
    parser.add_argument(
        '--remap',
        nargs='+',
        action='extend',
        default=[],
        metavar='FROM:=TO',
        help='publish bag topic FROM on TO (e.g. /submap:=/robot/submap)',
    )
    parser.add_argument(
        '--clock',
        type=float,
        nargs='?',
        const=40.0,
        default=0.0,
        metavar='HZ',
        help='publish /clock from the bag time, HZ times a second (default 40 when given)',
    )
    parser.add_argument('-l', '--loop', action='store_true', help='play the bag again and again')
    parser.add_argument(
        '--reliability',
        choices=['reliable', 'best_effort'],
        default='reliable',
        help='publisher reliability (default: reliable)',
    )
    parser.add_argument(
        '--wait',
        type=float,
        default=0.0,
        metavar='SECONDS',
        help='wait up to this long for a subscriber on every topic before playing (default: 0)',
    )
    parser.add_argument('--quiet', action='store_true', help='no progress bar')
    parser.set_defaults(func=run)


def _bag_message_count(path: str) -> int | None:
    try:
        from forestlpr_ros.io.bag import bag_topics

        return sum(topic.count for topic in bag_topics(path).values())
    except Exception:
        return None


def run(args: argparse.Namespace) -> int:
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from tqdm import tqdm

    from forestlpr_ros.ros.player import parse_remap, play_bag

    remaps = dict(parse_remap(item) for item in args.remap)
    if args.clock < 0:
        from forestlpr_ros.errors import BadConfig

        raise BadConfig(f'--clock must be > 0 Hz, got {args.clock!r}')
    rclpy.init(args=['--ros-args'])  # our own flags are argparse's, not ROS's
    node = rclpy.create_node('forestlpr_play')
    total = None if args.loop else _bag_message_count(args.bag)
    bar = tqdm(
        total=total, unit='msg', disable=args.quiet or not sys.stderr.isatty(), file=sys.stderr
    )
    try:
        stats = play_bag(
            node,
            args.bag,
            rate=args.rate,
            topics=args.topics,
            reliability=args.reliability,
            wait_for_subscribers_s=args.wait,
            remaps=remaps,
            clock_hz=args.clock,
            loop=args.loop,
            on_message=lambda topic, stamp_ns: bar.update(1),
            should_stop=lambda: not rclpy.ok(),
        )
    except (KeyboardInterrupt, ExternalShutdownException):
        print('forestlpr play: interrupted', file=sys.stderr)
        return 130
    finally:
        bar.close()
        node.destroy_node()
        rclpy.try_shutdown()
    counts = ', '.join(
        f'{topic}: {count}' if topic not in remaps else f'{topic} -> {remaps[topic]}: {count}'
        for topic, count in stats.published.items()
    )
    clock = f', {stats.clock_messages} /clock' if args.clock else ''
    print(
        f'published {stats.total} messages in {stats.duration_s:.1f} s '
        f'(bag {stats.bag_duration_s:.1f} s, rate {args.rate:g}, {stats.passes} passes'
        f'{clock}): {counts}'
    )
    if stats.skipped_topics:
        print(f'skipped (type not importable): {", ".join(stats.skipped_topics)}')
    return 0
