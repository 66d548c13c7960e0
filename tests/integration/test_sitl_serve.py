"""`sitl serve CONFIG`: the paper's five vehicles in one process, each on its own port with its
own system id; Ctrl-C stops it cleanly and leaves telemetry logs pymavlink can read."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from sitl.serve import read_truth  # noqa: E402

pytestmark = [pytest.mark.integration, pytest.mark.slow]

ROOT = Path(__file__).resolve().parents[2]
N = 5


def consecutive_free_ports(n: int) -> list[socket.socket]:
    """n bound UDP sockets on consecutive ports (the vehicles stream to base + i)."""
    rng = np.random.default_rng()
    for _ in range(200):
        base = int(rng.integers(20000, 60000))
        socks: list[socket.socket] = []
        try:
            for i in range(n):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind(("127.0.0.1", base + i))
            return socks
        except OSError:
            for s in socks:
                s.close()
    raise RuntimeError("no block of free UDP ports found")


def recv_messages(
    sock: socket.socket, parser: mavlink.MAVLink, timeout: float
) -> list[tuple[object, tuple]]:
    sock.settimeout(timeout)
    try:
        data, addr = sock.recvfrom(65535)
    except TimeoutError:
        return []
    return [(m, addr) for m in parser.parse_buffer(data) or []]


def test_five_vehicles_ports_ids_clean_stop_and_logs(tmp_path: Path) -> None:
    socks = consecutive_free_ports(N)
    base = socks[0].getsockname()[1]
    cfg_path = tmp_path / "paper.toml"
    cfg_path.write_text(
        (ROOT / "configs" / "paper.toml").read_text(encoding="utf-8")
        + f"\n[sitl]\nmavlink_base_port = {base}\n"
        + "mavlink_bind_base_port = 0\ngcs_bind_base_port = 0\n",
        encoding="utf-8",
    )
    out = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "sitl.cli", "serve", str(cfg_path), "--out", str(out), "--no-gcs"],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        parsers = [mavlink.MAVLink(None, srcSystem=245, srcComponent=190) for _ in range(N)]
        for p in parsers:
            p.robust_parsing = True
        vehicle_addr: dict[int, tuple] = {}
        deadline = time.monotonic() + 30
        while len(vehicle_addr) < N and time.monotonic() < deadline:
            for i, s in enumerate(socks):
                for m, addr in recv_messages(s, parsers[i], 0.05):
                    if m.get_type() == "HEARTBEAT":
                        assert m.get_srcSystem() == i + 1  # port base + i carries system i + 1
                        assert m.autopilot == mavlink.MAV_AUTOPILOT_PX4
                        vehicle_addr[i] = addr
            assert proc.poll() is None, "sitl serve exited early"
        assert len(vehicle_addr) == N
        assert len(set(vehicle_addr.values())) == N  # five distinct endpoints

        # Each endpoint answers commands sent back on its link with its own identity.
        for i, s in enumerate(socks):
            mav = parsers[i]
            s.sendto(
                mav.command_long_encode(i + 1, 1, 520, 0, 1, 0, 0, 0, 0, 0, 0).pack(mav),
                vehicle_addr[i],
            )
        answered: dict[int, set[str]] = {i: set() for i in range(N)}
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and any(len(v) < 2 for v in answered.values()):
            for i, s in enumerate(socks):
                for m, _ in recv_messages(s, parsers[i], 0.02):
                    if m.get_type() == "COMMAND_ACK" and m.command == 520:
                        assert m.result == 0 and m.get_srcSystem() == i + 1
                        answered[i].add("ack")
                    elif m.get_type() == "AUTOPILOT_VERSION":
                        assert m.uid == i + 1
                        answered[i].add("version")
        assert all(v == {"ack", "version"} for v in answered.values())
        # Arm vehicle 3 only.
        mav = parsers[3]
        time.sleep(1.0)  # position estimate valid after 1 s
        socks[3].sendto(
            mav.command_long_encode(4, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(mav), vehicle_addr[3]
        )
        deadline = time.monotonic() + 5
        armed = False
        while time.monotonic() < deadline and not armed:
            for m, _ in recv_messages(socks[3], mav, 0.05):
                armed |= m.get_type() == "HEARTBEAT" and bool(m.base_mode & 128)
        assert armed
        time.sleep(1.2)  # let the truth files flush once
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            stdout, stderr = proc.communicate(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.communicate()
            raise
        for s in socks:
            s.close()
    assert proc.returncode == 0, stderr
    assert "stopped" in stdout

    # Run folder: tlogs readable by pymavlink's mavlogdump, truth, events and statistics.
    for i in range(N):
        tlog = out / f"vehicle{i}.tlog"
        assert tlog.stat().st_size > 0
    dump = subprocess.run(
        [
            sys.executable,
            str(Path(sys.executable).parent / "mavlogdump.py"),
            "--types",
            "HEARTBEAT",
            str(out / "vehicle3.tlog"),
        ],
        capture_output=True,
        text=True,
        timeout=60,
        env={**os.environ, "MAVLINK20": "1"},
    )
    assert dump.returncode == 0, dump.stderr
    assert dump.stdout.count("HEARTBEAT") >= 2
    truth = read_truth(out, 3)
    assert len(truth["t"]) > 10 and truth["armed"][-1] == 1.0
    assert np.all(np.diff(truth["t"]) > 0)
    events = [
        json.loads(line) for line in (out / "events.jsonl").read_text(encoding="utf-8").splitlines()
    ]
    assert any(e["kind"] == "arm" and e["vehicle"] == 3 for e in events)
    stats = json.loads((out / "sitl_stats.json").read_text(encoding="utf-8"))
    assert [v["system_id"] for v in stats["vehicles"]] == [1, 2, 3, 4, 5]
    assert stats["vehicles"][3]["mavlink"]["rx_messages"] >= 2
