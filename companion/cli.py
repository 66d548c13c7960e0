"""`companion`: one vehicle's companion process (leader or follower by config).

    companion run CONFIG --vehicle ID [--mavlink URL] [--zenoh ENDPOINT]
                  [--backend pymavlink|mavsdk] [--out DIR] [--rt-priority N]
                  [--log-level LEVEL]

The role comes from the config (vehicle 0 leads, 1..N follow). `--mavlink` takes MAVSDK-style
URLs (``udpin://:14541``, ``udpout://host:port``, ``tcpout://host:5760``,
``serial:///dev/ttyACM0:921600``) or pymavlink ones (``udpin:0.0.0.0:14541``, ``tcp:host:5760``,
``/dev/ttyUSB0,57600``); the default is PX4 multi-vehicle SITL's ``udpin://0.0.0.0:14540+ID``.
`--zenoh` is the Zenoh router (default ``network.router_endpoint``). Exit codes: 0 mission
complete and landed, 1 failure (vehicle silent or refusing, failsafe landing), 2 bad config or
argument, 130 stopped by Ctrl-C / SIGTERM (after landing).
"""

from __future__ import annotations

import argparse
import asyncio
import re
from collections.abc import Sequence
from pathlib import Path

from companion.cli_common import (
    add_common_arguments,
    guarded,
    limit_math_threads,
    load_config,
    setup_logging,
    slice_ms,
)
from companion.errors import ConfigError
from companion.sched import RT_PRIORITY_MAX, RT_PRIORITY_MIN, check_rt_priority

_ZENOH_ENDPOINT = re.compile(r"^(tcp|udp|tls|quic|ws|unixsock-stream)/\S+$")


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="companion",
        description="Formation companion: flies one vehicle of the swarm over MAVLink, "
        "exchanging s(t) with the others over Zenoh.",
    )
    add_common_arguments(p)
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    run = sub.add_parser(
        "run",
        help="fly one vehicle: connect, take off, fly the formation, land",
        description="Fly vehicle ID of the scenario (0 = leader, 1..N followers).",
    )
    run.add_argument("config", help="scenario TOML file, e.g. configs/paper.toml")
    run.add_argument(
        "--vehicle",
        type=int,
        required=True,
        metavar="ID",
        help="vehicle id: 0 = leader, 1..N followers",
    )
    run.add_argument(
        "--mavlink",
        metavar="URL",
        help="autopilot connection (default udpin://0.0.0.0:<sitl.mavlink_base_port + "
        "ID>, PX4 multi-vehicle SITL); e.g. udpin://:14540, tcpout://127.0.0.1:5760 "
        "(ArduPilot SITL), serial:///dev/ttyACM0:921600",
    )
    run.add_argument(
        "--zenoh",
        metavar="ENDPOINT",
        help="Zenoh router to connect to (default network.router_endpoint, "
        "e.g. tcp/127.0.0.1:7447)",
    )
    run.add_argument(
        "--backend",
        default="pymavlink",
        choices=["pymavlink", "mavsdk"],
        help="vehicle-link backend (default pymavlink; mavsdk = PX4 via MAVSDK)",
    )
    run.add_argument(
        "--out",
        type=Path,
        metavar="DIR",
        help="folder for this vehicle's logs (time series, events, .tlog, summary)",
    )
    run.add_argument(
        "--rt-priority",
        type=_rt_priority,
        metavar="N",
        help="fly the control loop under SCHED_FIFO priority N (1..99; needs root, "
        "CAP_SYS_NICE or an rtprio limit; default: normal priority)",
    )
    run.add_argument(
        "--slice-ms",
        type=slice_ms,
        default=0.0,
        metavar="MS",
        help="ask the kernel for time slices of MS ms (0.1..100), so that the control loop "
        "preempts longer-running work on this computer when it wakes (Linux 6.12+, no privilege "
        "needed; default 0: the kernel's slices)",
    )
    return p  # fmt: skip


def _rt_priority(text: str) -> int:
    try:
        return check_rt_priority(int(text))
    except ValueError as exc:  # not an integer, or out of range
        raise argparse.ArgumentTypeError(
            f"expected an integer {RT_PRIORITY_MIN}..{RT_PRIORITY_MAX}, got {text!r}"
        ) from exc


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    limit_math_threads()
    tag = f"uav{args.vehicle}" if args.command == "run" else "companion"
    setup_logging(args.log_level, tag)

    def body() -> int:
        from companion.mavlink_url import default_vehicle_url, parse_mavlink_url  # noqa: PLC0415

        cfg = load_config(args.config)
        n = cfg.n_followers
        if not 0 <= args.vehicle <= n:
            raise ConfigError(f"--vehicle: expected a vehicle id in 0..{n}, got {args.vehicle}")
        url = args.mavlink or default_vehicle_url(cfg.sitl.mavlink_base_port, args.vehicle)
        parse_mavlink_url(url)  # a malformed URL is a ConfigError: one line, exit 2
        if args.zenoh is not None and not _ZENOH_ENDPOINT.match(args.zenoh):
            raise ConfigError(
                f"--zenoh: expected a Zenoh endpoint such as tcp/127.0.0.1:7447, got {args.zenoh!r}"
            )
        from companion.node import run_companion  # noqa: PLC0415 - zenoh, pymavlink

        return asyncio.run(
            run_companion(
                cfg,
                args.vehicle,
                mavlink_url=url,
                zenoh_endpoint=args.zenoh,
                backend=args.backend,
                out_dir=args.out,
                rt_priority=args.rt_priority,
                slice_s=1e-3 * args.slice_ms,
            )
        )

    return guarded(body)


if __name__ == "__main__":
    raise SystemExit(main())
