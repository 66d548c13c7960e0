"""Fixtures shared by the whole suite."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from hypothesis import settings
from threadpoolctl import threadpool_limits

os.environ.setdefault("MAVLINK20", "1")  # pymavlink picks its dialect at import time
os.environ.setdefault("MPLBACKEND", "Agg")
threadpool_limits(limits=1)  # as the CLIs do (companion.cli_common.limit_math_threads)

# Shared 2-core CI machines stall for tens of ms: a per-example deadline only measures that.
settings.register_profile("shared-machine", deadline=None)
settings.load_profile("shared-machine")

ROOT = Path(__file__).resolve().parent.parent
PAPER = ROOT / "configs" / "paper.toml"


@pytest.fixture(scope="session")
def paper_config():
    from companion.config import load

    return load(PAPER)


@pytest.fixture(scope="session")
def paper_planner(paper_config):
    """One planner for the paper scenario (its roadmap is built once per session)."""
    from companion.planner import Planner

    return Planner(paper_config)
