"""``hydra-data``: prepare training data for ``hydra-train``.

    hydra-data convert-bag BAG [BAG ...] --out DIR [--image-topic T] [--odom-topic T] [--cmd-topic T]
               [--rate 4] [--image-tolerance 0.2] [--gap 1] [--backward 0.05] [--min-frames 21]
               [--jpeg-quality 95]

``convert-bag`` turns ROS 1 / ROS 2 bags into GNM trajectory folders plus ``DIR/dataset.json``
(see :mod:`hydra_server.training.bags` for the resampling and splitting rules). Any error is one
line on stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from .cli import _Parser, _positive_float, _positive_int

__all__ = ["build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    from .bags import BagConfig

    d = BagConfig()
    parser = _Parser(prog="hydra-data", description="Prepare training data for hydra-train.")
    sub = parser.add_subparsers(dest="command", required=True)
    c = sub.add_parser("convert-bag", help="ROS 1 / ROS 2 bags -> GNM trajectory folders",
                       description="Convert ROS 1 .bag and ROS 2 (sqlite3 / MCAP) bags into GNM trajectory "
                                   "folders that hydra-train --data reads.")
    c.add_argument("bags", nargs="+", metavar="BAG", help="a ROS 1 .bag file or a ROS 2 bag directory")
    c.add_argument("--out", required=True, help="dataset directory to write (one folder per trajectory)")
    c.add_argument("--image-topic", default=d.image_topic, help="sensor_msgs Image or CompressedImage")
    c.add_argument("--odom-topic", default=d.odom_topic, help="nav_msgs Odometry")
    c.add_argument("--cmd-topic", default=d.cmd_topic, help="geometry_msgs Twist or TwistStamped")
    c.add_argument("--rate", type=_positive_float, default=d.rate, help="output frame rate, Hz (GNM: 4)")
    c.add_argument("--image-tolerance", type=_positive_float, default=d.image_tolerance,
                   help="oldest image a tick may use, seconds")
    c.add_argument("--gap", type=_positive_float, default=d.gap,
                   help="split where odometry or commands are silent this long, seconds")
    c.add_argument("--backward", type=_positive_float, default=d.backward,
                   help="split where the robot moves backwards more than this between frames, metres")
    c.add_argument("--min-frames", type=_positive_int, default=d.min_frames,
                   help="drop shorter segments (a training window needs context + horizon + 1 = 21)")
    c.add_argument("--jpeg-quality", type=_positive_int, default=d.jpeg_quality, help="1..100")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from .bags import BagConfig, convert_bags

    out = Path(args.out)
    if out.exists() and not out.is_dir():
        print(f"hydra-data: error: --out {args.out}: exists and is not a directory (expected the dataset "
              f"directory to write)", file=sys.stderr)
        return 2
    try:
        cfg = BagConfig(image_topic=args.image_topic, odom_topic=args.odom_topic, cmd_topic=args.cmd_topic,
                        rate=args.rate, image_tolerance=args.image_tolerance, gap=args.gap, backward=args.backward,
                        min_frames=args.min_frames, jpeg_quality=args.jpeg_quality)
        summary = convert_bags(args.bags, args.out, cfg)
    except (ValueError, OSError) as e:
        print(f"hydra-data: error: {e}", file=sys.stderr)
        return 2
    for path, b in zip(args.bags, summary["bags"]):
        if b["trajectories"]:
            print(f"{path}: {len(b['trajectories'])} trajectories, {b['frames']} frames")
        else:
            print(f"{path}: no usable segment (dropped: {b['dropped']}); nothing written", file=sys.stderr)
    print(f"{args.out}: {summary['segments']} trajectories, {summary['frames']} frames (dataset.json)")
    return 0


def cli() -> int:
    """The ``hydra-data`` console script: :func:`main` inside :func:`hydra_client.command.run_command`."""
    from hydra_client.command import run_command

    return run_command(main, prog="hydra-data")


if __name__ == "__main__":
    sys.exit(cli())
