"""Functional core, imperative shell: the import rules of STYLE.md, checked on the source."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SHELL = {
    "companion.clock", "companion.transport", "companion.vehicle_link", "companion.link_pymavlink",
    "companion.link_mavsdk", "companion.node", "companion.cli", "companion.cli_common",
    "companion.sched",
}  # fmt: skip
# I/O, concurrency and the middleware belong to the shell
FORBIDDEN_IN_CORE = {"asyncio", "socket", "threading", "zenoh", "pymavlink", "mavsdk", "logging",
                     "subprocess", "signal"}  # fmt: skip
# time.perf_counter measures the planner's own stages for its stats; it never changes a result
TIMING_ALLOWED = {"companion.planner", "companion.qp"}


def imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module)
    return out


def modules(package: str) -> list[tuple[str, Path]]:
    return [(f"{package}.{p.stem}", p) for p in sorted((ROOT / package).glob("*.py"))]


@pytest.mark.parametrize(("name", "path"), modules("companion"))
def test_companion_never_imports_sitl(name: str, path: Path) -> None:
    bad = {m for m in imports(path) if m == "sitl" or m.startswith("sitl.")}
    assert not bad, f"{name} imports {bad}: the companion must run with no simulator"


@pytest.mark.parametrize(
    ("name", "path"), [(n, p) for n, p in modules("companion") if n not in SHELL]
)
def test_core_imports_no_shell(name: str, path: Path) -> None:
    found = imports(path)
    shell = {m for m in found if m in SHELL}
    io = {m for m in found if m.split(".")[0] in FORBIDDEN_IN_CORE}
    clocks = {m for m in found if m == "time"} - ({"time"} if name in TIMING_ALLOWED else set())
    assert not shell | io | clocks, f"core module {name} imports {shell | io | clocks}"


@pytest.mark.parametrize(("lib", "allowed"), [
    ("osqp", {"companion.qp"}),
    ("zenoh", {"companion.transport", "sitl.router"}),
])  # fmt: skip
def test_third_party_stays_in_its_module(lib: str, allowed: set[str]) -> None:
    users = {n for n, p in modules("companion") + modules("sitl")
             if any(m.split(".")[0] == lib for m in imports(p))}  # fmt: skip
    assert users <= allowed, f"{lib} used in {sorted(users - allowed)}"
