"""Free loopback ports for runs that must not collide: parallel tests, benchmarks, `sitl up`.

A port found free may be taken by someone else before it is bound again; callers that bind
right away (within milliseconds) are fine on a test machine, and `sitl up` checks its ports
before it starts anything.
"""

from __future__ import annotations

import socket
from pathlib import Path

import numpy as np


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    """A port on 127.0.0.1 that the OS just handed out (TCP by default)."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def free_udp_port() -> int:
    return free_port(socket.SOCK_DGRAM)


def free_endpoint() -> str:
    """A Zenoh endpoint on a free loopback TCP port."""
    return f"tcp/127.0.0.1:{free_port()}"


def _ephemeral_low() -> int:
    """Where the OS starts handing out ports to sockets bound to port 0 (Linux; else 32768)."""
    try:
        return int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return 32768


def free_udp_block(n: int, attempts: int = 500) -> int:
    """A base port with n consecutive free UDP ports on 127.0.0.1 (PX4's 14540+i layout).

    Chosen below the OS's ephemeral range: a block inside it could be handed to some process's
    port-0 socket (the SITL's own, Zenoh's) between this check and the companions binding it.
    """
    rng = np.random.default_rng()
    high = max(min(_ephemeral_low(), 60000) - n, 20001)
    for _ in range(attempts):
        base = int(rng.integers(20000, high))
        socks = []
        try:
            for i in range(n):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind(("127.0.0.1", base + i))
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
        return base
    raise RuntimeError(f"no block of {n} free UDP ports on 127.0.0.1")


def loopback_overrides(n_vehicles: int) -> dict[str, dict[str, object]]:
    """Config sections that move a scenario onto free loopback ports: the Zenoh router, the
    PX4-style MAVLink block (14540+i layout), OS-chosen bind ports and the GCS port."""
    return {
        "network": {"router_endpoint": free_endpoint()},
        "sitl": {
            "mavlink_base_port": free_udp_block(n_vehicles),
            "mavlink_bind_base_port": 0,
            "gcs_port": free_udp_port(),
        },
    }
