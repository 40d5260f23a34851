"""The `fastadapt` console script: one subcommand per job. The service's commands are in
service/cli.py, the research commands in research/cli.py, the ROS 2 node in clients/ros.py; this
file only wires them."""

import argparse
import sys

RESEARCH_MODULES = {"research", "airhockey", "matplotlib", "sklearn", "tqdm"}


def build_parser() -> argparse.ArgumentParser:
    from service import cli as service_cli

    p = argparse.ArgumentParser(prog="fastadapt", description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="command", required=True)
    try:
        from research import cli as research_cli
    except ModuleNotFoundError:  # a serving install (the Docker image): the service's commands only
        p.epilog = "the research commands need the research extra: pip install '.[research]'"
    else:
        research_cli.add_commands(sub)
    service_cli.add_commands(sub)
    r = sub.add_parser("ros", help="the ROS 2 node of a robot cell, a client of a running service (docs/ROS2.md)")
    r.set_defaults(run=_ros)
    r.epilog = "ROS arguments follow it: fastadapt ros --ros-args -p user_id:=alice -p url:=http://..."
    return p


def _ros(args) -> int:
    try:
        from clients import ros
    except ModuleNotFoundError as e:
        if not (e.name or "").startswith(("rclpy", "rcl_", "geometry_msgs", "nav_msgs", "sensor_msgs", "std_msgs")):
            raise
        print("error: `fastadapt ros` needs the ros extra: pip install '.[ros]'", file=sys.stderr)
        return 2
    return ros.main(args.ros_args)


def main(argv=None) -> int:
    from models.contract import ContractError

    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    if args.command == "ros":  # what follows is ROS's (--ros-args ...)
        args.ros_args = extra
    elif extra:
        parser.error(f"unrecognized arguments: {' '.join(extra)}")
    try:
        code = args.run(args)
    except (ContractError, OSError) as e:  # bad data, checkpoint or path: one line
        print(f"error: {e}", file=sys.stderr)
        return 2
    except SystemExit as e:  # a StartupError or UsageError: its one line
        if not isinstance(e.code, str):
            raise
        print(e.code, file=sys.stderr)
        return 2
    except ModuleNotFoundError as e:
        if (e.name or "").split(".")[0] not in RESEARCH_MODULES:
            raise
        print(f"error: `fastadapt {args.command}` needs the research extra: pip install '.[research]'", file=sys.stderr)
        return 2
    return code if isinstance(code, int) else 0


if __name__ == "__main__":
    sys.exit(main())
