"""`sitl`: the simulated world — vehicles, network emulator, whole swarm, batch runs, figures."""

from __future__ import annotations

import argparse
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


def _vehicle_ids(text: str) -> set[int]:
    try:
        ids = {int(v) for v in text.split(",") if v.strip()}
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected vehicle ids like 1,2 — got {text!r}") from None
    if any(i < 0 for i in ids):
        raise argparse.ArgumentTypeError(f"vehicle ids are >= 0, got {text!r}")
    return ids


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="sitl",
        description="Simulated world for the formation companion stack (all on loopback).",
    )
    add_common_arguments(p)
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    up = sub.add_parser(
        "up",
        help="the main job: router, SITL vehicles and one companion per vehicle; writes a run",
    )
    up.add_argument("config", help="scenario TOML file, e.g. configs/paper.toml")
    up.add_argument("--out", type=Path, help="run folder (default runs/<timestamp>-<name>/)")
    up.add_argument(
        "--backend",
        default="pymavlink",
        choices=["pymavlink", "mavsdk"],
        help="vehicle-link backend of the companions (default: pymavlink)",
    )
    up.add_argument(
        "--mavsdk-vehicles",
        default=set(),
        type=_vehicle_ids,
        help="comma-separated vehicle ids that use the mavsdk backend, e.g. 1,2",
    )
    up.add_argument(
        "--slice-ms",
        type=slice_ms,
        default=0.0,
        metavar="MS",
        help="every companion's `companion run --slice-ms` (default 0: the kernel's slices)",
    )
    up.add_argument("--no-plots", action="store_true", help="skip the figures")

    serve = sub.add_parser("serve", help="only the simulated vehicles (PX4-like MAVLink endpoints)")
    serve.add_argument("config", help="scenario TOML file")
    serve.add_argument(
        "--speed", type=float, default=1.0, help="simulation speed factor (default 1)"
    )
    serve.add_argument("--out", type=Path, help="folder for telemetry logs and ground truth")
    serve.add_argument("--no-gcs", action="store_true", help="do not stream to the GCS port 14550")

    router = sub.add_parser(
        "router",
        help="only the network emulator (a Zenoh router that delays, "
        "drops and gates messages by topology)",
    )
    router.add_argument("config", help="scenario TOML file")
    router.add_argument(
        "--listen", help="Zenoh endpoint to listen on (default network.router_endpoint)"
    )
    router.add_argument("--out", type=Path, help="folder for the router statistics")
    router.add_argument(
        "--epoch",
        type=float,
        help="shared-clock time (Unix s) of the topology schedule's t = 0 (default: now)",
    )

    batch = sub.add_parser(
        "batch",
        help="the scenario in one process, lock-step, deterministic, much faster than real time",
    )
    batch.add_argument("config", help="scenario TOML file")
    batch.add_argument("--out", type=Path, help="run folder (default runs/<timestamp>-<name>/)")
    batch.add_argument("--no-plots", action="store_true", help="skip the figures and the GIF")

    plot = sub.add_parser("plot", help="(re)draw the figures of a run folder")
    plot.add_argument("run_dir", type=Path, help="a folder written by `sitl up` or `sitl batch`")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    limit_math_threads()
    setup_logging(args.log_level, "sitl")

    def body() -> int:
        if args.command == "plot":
            from sitl.plots import plot_cli

            return plot_cli(args.run_dir)
        cfg = load_config(args.config)
        if args.command == "serve":
            from sitl.serve import serve

            return serve(cfg, speed=args.speed, out_dir=args.out, gcs=not args.no_gcs)
        if args.command == "router":
            from sitl.router import run_router

            return run_router(
                cfg,
                listen=args.listen,
                out_dir=args.out,
                epoch=args.epoch,
                config_path=Path(args.config),
            )
        if args.command == "batch":
            from sitl.batch import run_batch_cli

            return run_batch_cli(
                cfg, config_path=Path(args.config), out_dir=args.out, plots=not args.no_plots
            )
        from sitl.launch import run_up

        mavsdk_ids = args.mavsdk_vehicles
        return run_up(
            cfg,
            config_path=Path(args.config),
            out_dir=args.out,
            backend=args.backend,
            mavsdk_vehicles=mavsdk_ids,
            plots=not args.no_plots,
            slice_ms=args.slice_ms,
        )

    return guarded(body)


if __name__ == "__main__":
    raise SystemExit(main())
