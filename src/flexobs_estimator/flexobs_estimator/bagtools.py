"""flexobs bag tools: record, play and re-estimate rosbag2 bags (rosbags; no rosbag2 needed).

    python -m flexobs_estimator.bagtools record [--topics T ...] [--storage mcap|sqlite3]
                                                [--duration S] -o DIR
    python -m flexobs_estimator.bagtools play DIR [--rate R] [--loop] [--start-offset S]
                                              [--topics T ...] [--clock [HZ]]
    python -m flexobs_estimator.bagtools reestimate DIR -o OUT [--params FILE] [--json] [--strict]
    python -m flexobs_estimator.bagtools recover DIR_OR_PARTIAL [-o OUT] [--json]

(`./flexobs record|play|reestimate|recover ...`). Errors in the input (missing or corrupt bag,
missing topics, unknown types, bad options) print one line and exit 1; an output bag is
written to a hidden temp dir next to its final name and renamed only once complete (the
recorder's bag is written at its final name, see bag_record, and recovered by recover).
Damaged messages that play and reestimate skip are counted on one stderr line; --strict
makes them an error (exit 1).
"""

from __future__ import annotations

import argparse
import os
import sys
import traceback

from .bag_common import BagError
from .bag_common import OneLineParser as _Parser
from .bag_common import nonneg_float as _nonneg

EPILOG = "Set FLEXOBS_DEBUG=1 to see tracebacks of unexpected errors."


def _positive(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not v > 0 or v != v or v == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0: {text!r}")
    return v


def build_parser() -> argparse.ArgumentParser:
    top = _Parser(prog="flexobs bagtools", description=__doc__.split("\n\n")[0], epilog=EPILOG)
    subs = top.add_subparsers(dest="cmd", required=True,
                              metavar="{record,play,reestimate,recover}",
                              parser_class=_Parser)

    rec = subs.add_parser(
        "record", help="record topics to a rosbag2 bag", epilog=EPILOG,
        prog="flexobs record",
        description="Record ROS 2 topics into a rosbag2 bag. By default every /flexobs/... "
                    "topic is recorded, including topics that appear later; each is subscribed "
                    "with a QoS matching its publishers (best-effort publishers -> best-effort). "
                    "Stops on Ctrl-C (SIGINT/SIGTERM) or after --duration; the bag is then "
                    "closed (metadata.yaml written). Metadata has message counts, offered QoS, "
                    "types. DIR is written from the start and saved every --flush-period: a "
                    "recorder killed (SIGKILL, a crash) leaves DIR without metadata.yaml, which "
                    "'./flexobs recover DIR' turns into a bag.")
    rec.add_argument("-o", "--output", required=True, metavar="DIR",
                     help="bag directory to create (must not exist)")
    rec.add_argument("--topics", nargs="+", metavar="T",
                     help="record only these topics (default: every /flexobs/... topic)")
    rec.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap",
                     help="storage plugin (default: mcap, as Jazzy's ros2 bag record)")
    rec.add_argument("--duration", type=_positive, metavar="S",
                     help="stop after S seconds (default: until Ctrl-C)")
    rec.add_argument("--compress", action="store_true",
                     help="zstd-compress the mcap chunks (about half the size for flexobs data)")
    rec.add_argument("--reserialize", action="store_true",
                     help="decode and re-encode every message with rosbags (canonical bytes, "
                          "zeroed padding; about 1.5-2x the recorder's CPU). Default: check each "
                          "message's CDR "
                          "structure and cut trailing bytes strict readers reject")
    rec.add_argument("--flush-period", type=_positive, default=0.5, metavar="S",
                     help="write the recorded messages out every S seconds (default 0.5): a "
                          "killed recorder loses at most the last S seconds")
    rec.add_argument("--json", action="store_true", help="print a JSON summary on stdout")

    play = subs.add_parser(
        "play", help="play a bag back onto its topics", epilog=EPILOG, prog="flexobs play",
        description="Publish a bag's messages with their recorded timing divided by --rate, "
                    "each topic with the QoS recorded in the bag's metadata.")
    play.add_argument("bag", metavar="DIR", help="rosbag2 bag directory")
    play.add_argument("--rate", type=_positive, default=1.0, metavar="R",
                      help="playback speed factor (default 1.0)")
    play.add_argument("--loop", action="store_true", help="play again and again until Ctrl-C")
    play.add_argument("--start-offset", type=_nonneg, default=0.0, metavar="S",
                      help="skip the first S seconds of the bag")
    play.add_argument("--topics", nargs="+", metavar="T", help="play only these topics")
    play.add_argument("--clock", nargs="?", type=_positive, const=40.0, default=None,
                      metavar="HZ", help="also publish /clock (playback time) at HZ "
                      "(default 40 Hz when given) for use_sim_time nodes")
    play.add_argument("--wait-for-subscribers", type=_nonneg, default=0.0, metavar="S",
                      help="wait up to S seconds for a subscriber on every played topic "
                           "before starting (default 0: start at once)")
    play.add_argument("--strict", action="store_true",
                      help="exit 1 if any message was damaged (undecodable: skipped, never "
                           "published); without it their count is a warning on stderr")
    play.add_argument("--json", action="store_true", help="print a JSON summary on stdout")

    ree = subs.add_parser(
        "reestimate", help="re-run the estimator over a bag offline", epilog=EPILOG,
        prog="flexobs reestimate",
        description="Run the estimator core directly on the bag's measurement topics "
                    "(/flexobs/joint_angles, /flexobs/curvatures, /flexobs/measured_torques), "
                    "as fast as possible and deterministically, and write its outputs (the live "
                    "estimator's topics and types) into a new bag OUT. The log time of each "
                    "output is that of the input message that completed its sample.")
    ree.add_argument("bag", metavar="DIR", help="input rosbag2 bag directory")
    ree.add_argument("-o", "--output", required=True, metavar="OUT",
                     help="bag directory to create (must not exist)")
    ree.add_argument("--params", metavar="FILE",
                     help="estimator parameters, YAML: a flat mapping or a ROS 2 params file "
                          "(<node>: ros__parameters: ...); default: the shipped "
                          "config/estimator.yaml, as ./flexobs demo uses")
    ree.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap",
                     help="storage plugin of OUT (default: mcap)")
    ree.add_argument("--json", action="store_true", help="print a JSON summary on stdout")
    ree.add_argument("--strict", action="store_true",
                     help="exit 1, and write no OUT, if any input message was damaged: skipped "
                          "by the estimator (undecodable, bad size/names/kind, non-finite, late, "
                          "duplicate) or a sample left incomplete by one; without it their counts "
                          "are one warning line on stderr (and 'damage' in --json)")

    rcv = subs.add_parser(
        "recover", help="turn an unfinished bag (killed recorder) into a bag", epilog=EPILOG,
        prog="flexobs recover",
        description="Read the files of an unfinished bag (no metadata.yaml: a recorder killed "
                    "with SIGKILL, a crash; or a hidden .NAME.partial-* directory) as a stream, "
                    "keep every complete message (a file cut in a record ends at the last whole "
                    "one; messages whose CDR does not hold a whole message of their type are "
                    "dropped and counted) and write them into a new bag with the recorded types "
                    "and QoS. Reports the counts per topic. The source is not modified.")
    rcv.add_argument("bag", metavar="DIR_OR_PARTIAL",
                     help="the unfinished bag directory, its .NAME.partial-* directory, a .mcap "
                          "or .db3 file, or a missing NAME whose .NAME.partial-* exists")
    rcv.add_argument("-o", "--output", metavar="OUT",
                     help="bag directory to create (must not exist; default NAME.recovered "
                          "beside the bag)")
    rcv.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap",
                     help="storage plugin of OUT (default: mcap)")
    rcv.add_argument("--json", action="store_true", help="print a JSON summary on stdout")
    return top


def run(args: argparse.Namespace) -> int:
    if args.cmd == "record":
        from .bag_record import record_cli

        return record_cli(args.output, args.topics, args.storage, args.duration, args.json,
                          args.reserialize, args.compress, args.flush_period)
    if args.cmd == "play":
        from .bag_play import play_cli

        return play_cli(args.bag, args.rate, args.loop, args.start_offset, args.topics,
                        args.clock, args.wait_for_subscribers, args.json, args.strict)
    if args.cmd == "reestimate":
        from .bag_reestimate import reestimate_cli

        return reestimate_cli(args.bag, args.output, args.params, args.storage, args.json,
                              args.strict)
    if args.cmd == "recover":
        from .bag_recover import recover_cli

        return recover_cli(args.bag, args.output, args.storage, args.json)
    raise AssertionError(args.cmd)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    prog = f"flexobs {args.cmd}"
    try:
        return run(args)
    except BagError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # noqa: BLE001 - one line, unless debugging
        if os.environ.get("FLEXOBS_DEBUG"):
            traceback.print_exc()
        text = " ".join(str(exc).split())
        print(f"{prog}: error: {type(exc).__name__}: {text}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
