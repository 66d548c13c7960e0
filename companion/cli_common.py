"""What both command lines share: logging set-up, config loading and the exit-code policy."""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Callable
from pathlib import Path

from threadpoolctl import threadpool_limits

from companion.config import ScenarioConfig, load
from companion.errors import CompanionError, ConfigError
from companion.sched import check_slice

EXIT_OK, EXIT_FAILURE, EXIT_USAGE = 0, 1, 2


def add_common_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--log-level",
        default="INFO",
        choices=["DEBUG", "INFO", "WARNING", "ERROR"],
        help="logging verbosity (default: INFO)",
    )


def limit_math_threads() -> None:
    """One BLAS/OpenMP thread per process.

    Our matrices are small (a few hundred rows at most) and every process shares its cores with
    others: the autopilot link and Zenoh on a companion computer, the whole swarm under `sitl
    up`. OpenBLAS's worker threads spin-wait for each other, so on a loaded 2-core machine a
    102 x 102 solve took 15 ms instead of 50 us and replans ran 5-10x slower.
    """
    threadpool_limits(limits=1)


def setup_logging(level: str, tag: str) -> None:
    """Configure the root logger once; `tag` (e.g. 'uav1') prefixes every line."""
    logging.basicConfig(
        level=getattr(logging, level),
        format=f"%(asctime)s.%(msecs)03d {tag} %(levelname).1s %(name)s: %(message)s",
        datefmt="%H:%M:%S",
        stream=sys.stderr,
        force=True,
    )


def slice_ms(text: str) -> float:
    """argparse type of ``--slice-ms``: a time slice in ms, 0 for the kernel's default."""
    try:
        ms = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected a number of milliseconds, got {text!r}"
        ) from None
    try:
        return 1e3 * check_slice(1e-3 * ms)
    except ValueError as exc:  # out of range
        raise argparse.ArgumentTypeError(str(exc).removeprefix("time slice: ")) from exc


def load_config(path: str) -> ScenarioConfig:
    return load(Path(path))


def guarded(body: Callable[[], int]) -> int:
    """Run a command body: a config/usage error is one line and exit 2; a known runtime error is
    one line and exit 1; Ctrl-C is a clean exit 130."""
    try:
        return body()
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except CompanionError as exc:
        print(f"error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return EXIT_FAILURE
    except KeyboardInterrupt:
        return 130
