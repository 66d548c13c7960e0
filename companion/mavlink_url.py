"""MAVLink connection URLs: one parser for the forms MAVSDK and pymavlink users know.

Accepted (MAVSDK form, then pymavlink form, for the same endpoint):

==========================  =============================  =========================================
MAVSDK                      pymavlink                      meaning
==========================  =============================  =========================================
``udpin://[host]:port``     ``udpin:host:port``, ``udp:``  listen on UDP (host empty = all, 0.0.0.0)
``udpout://host:port``      ``udpout:host:port``           send to a UDP peer first
``tcpout://host:port``      ``tcp:host:port``              connect to a TCP server (ArduPilot SITL)
``tcpin://[host]:port``     ``tcpin:host:port``            accept one TCP client
``serial:///dev/ttyX[:b]``  ``/dev/ttyX[,b]``, ``COM3``    serial port, baud b (default 57600)
==========================  =============================  =========================================

MAVSDK's deprecated ``udp://`` and ``tcp://`` are read as ``udpin://`` and ``tcpout://``.
`parse_mavlink_url` returns a `MavlinkUrl`; `.mavsdk()` and `.pymavlink()` give what each
backend's open call wants. A malformed URL is a `ConfigError` that quotes it and shows the forms.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Literal

from companion.errors import ConfigError

__all__ = [
    "DEFAULT_SERIAL_BAUD",
    "MavlinkUrl",
    "default_vehicle_url",
    "parse_mavlink_url",
]

Kind = Literal["udpin", "udpout", "tcpout", "tcpin", "serial"]

DEFAULT_SERIAL_BAUD = 57600  # telemetry radios and MAVSDK's serial default

_FORMS = (
    "udpin://[host]:port, udpout://host:port, tcpout://host:port, tcpin://[host]:port, "
    "serial:///dev/ttyX[:baud] (MAVSDK) or udpin:host:port, udpout:host:port, tcp:host:port, "
    "tcpin:host:port, /dev/ttyX[,baud], COMn[,baud] (pymavlink)"
)
_HOST = re.compile(
    r"^(?:\d{1,3}(?:\.\d{1,3}){3}|[A-Za-z0-9](?:[A-Za-z0-9-]{0,62})(?:\.[A-Za-z0-9-]{1,63})*)$"
)
_WINDOWS_COM = re.compile(r"^(?:\\\\\.\\)?COM\d+$", re.IGNORECASE)
_SCHEMES: dict[str, Kind] = {
    "udpin": "udpin",
    "udp": "udpin",
    "udpout": "udpout",
    "tcpout": "tcpout",
    "tcp": "tcpout",
    "tcpin": "tcpin",
}
# pymavlink prefixes: its bare "tcp:" is a client, "udp:" listens (mavutil.mavlink_connection).
_PYMAVLINK_PREFIXES: dict[str, Kind] = {
    "udpin": "udpin",
    "udp": "udpin",
    "udpout": "udpout",
    "tcp": "tcpout",
    "tcpin": "tcpin",
}


@dataclass(frozen=True, slots=True)
class MavlinkUrl:
    """A parsed connection: network endpoints have host/port, serial ones device/baud."""

    kind: Kind
    host: str = ""  # "" = every interface (udpin, tcpin only)
    port: int = 0
    device: str = ""
    baud: int = 0
    text: str = ""  # what the user wrote, for messages

    @property
    def is_serial(self) -> bool:
        return self.kind == "serial"

    def mavsdk(self) -> str:
        """The URL for `Mavsdk.add_any_connection` (MAVSDK 2+ needs an explicit listen host)."""
        if self.kind == "serial":
            return f"serial://{self.device}:{self.baud}"
        host = self.host or "0.0.0.0"
        return f"{self.kind}://{host}:{self.port}"

    def pymavlink(self) -> tuple[str, int]:
        """(device, baud) for `mavutil.mavlink_connection(device, baud=...)`."""
        if self.kind == "serial":
            return self.device, self.baud
        prefix = {"udpin": "udpin", "udpout": "udpout", "tcpout": "tcp", "tcpin": "tcpin"}[
            self.kind
        ]
        host = self.host or "0.0.0.0"
        return f"{prefix}:{host}:{self.port}", 0

    def __str__(self) -> str:
        return self.text or self.mavsdk()


def _bad(url: str, why: str) -> ConfigError:
    return ConfigError(f"bad MAVLink URL {url!r}: {why} (expected one of {_FORMS})")


def _port(text: str, url: str) -> int:
    if not text.isdigit():
        raise _bad(url, f"port {text!r} is not a number")
    port = int(text)
    if not 1 <= port <= 65535:
        raise _bad(url, f"port {port} is outside 1..65535")
    return port


def _host_port(rest: str, kind: Kind, url: str) -> MavlinkUrl:
    host, sep, port = rest.rpartition(":")
    if not sep:
        raise _bad(url, "missing ':port'")
    if host.startswith("["):
        raise _bad(url, "IPv6 addresses are not supported")
    if host and not _HOST.match(host):
        raise _bad(url, f"host {host!r} is not an IPv4 address or host name")
    if not host and kind in ("udpout", "tcpout"):
        raise _bad(url, f"{kind} needs the peer's host")
    return MavlinkUrl(kind, host=host, port=_port(port, url), text=url)


def _serial(device: str, baud_text: str | None, url: str) -> MavlinkUrl:
    if not (device.startswith("/dev/") and len(device) > 5) and not _WINDOWS_COM.match(device):
        raise _bad(url, f"serial device {device!r} is neither /dev/... nor COMn")
    baud = DEFAULT_SERIAL_BAUD
    if baud_text is not None:
        if not baud_text.isdigit() or int(baud_text) <= 0:
            raise _bad(url, f"baud rate {baud_text!r} is not a positive integer")
        baud = int(baud_text)
    return MavlinkUrl("serial", device=device, baud=baud, text=url)


def _split_baud(rest: str, sep: str) -> tuple[str, str | None]:
    head, found, tail = rest.rpartition(sep)
    # Only a trailing all-digit part is a baud rate ("/dev/ttyACM0" has no separator at all).
    if found and tail.isdigit():
        return head, tail
    return rest, None


def parse_mavlink_url(url: str) -> MavlinkUrl:
    """Parse a MAVSDK- or pymavlink-style connection string; `ConfigError` when malformed."""
    if not isinstance(url, str):
        raise ConfigError(f"bad MAVLink URL {url!r}: expected a string")
    text = url.strip()
    if not text:
        raise _bad(url, "empty")
    if "://" in text:
        scheme, _, rest = text.partition("://")
        scheme = scheme.lower()
        if scheme == "serial":
            device, baud = _split_baud(rest, ":")
            return _serial(device, baud, url)
        if scheme not in _SCHEMES:
            raise _bad(url, f"unknown scheme {scheme!r}")
        return _host_port(rest, _SCHEMES[scheme], url)
    if text.startswith("/dev/") or _WINDOWS_COM.match(text.split(",")[0]):
        device, baud = _split_baud(text, ",")
        return _serial(device, baud, url)
    prefix, sep, rest = text.partition(":")
    if sep and prefix.lower() in _PYMAVLINK_PREFIXES:
        return _host_port(rest, _PYMAVLINK_PREFIXES[prefix.lower()], url)
    if sep and prefix.lower() == "serial":
        device, baud = _split_baud(rest, ",") if "," in rest else _split_baud(rest, ":")
        return _serial(device, baud, url)
    if sep:
        raise _bad(
            url, f"unknown prefix {prefix!r} (a bare host:port is ambiguous: say udpin or udpout)"
        )
    raise _bad(url, "not a URL, a serial device or host:port")


def default_vehicle_url(base_port: int, vehicle_id: int) -> str:
    """Where vehicle `vehicle_id`'s offboard stream arrives: ``udpin://0.0.0.0:<base + id>``.

    PX4 multi-vehicle SITL convention (DESIGN.md §4): instance i sends to 127.0.0.1:14540+i.
    """
    if vehicle_id < 0:
        raise ConfigError(f"vehicle id: expected >= 0, got {vehicle_id}")
    port = base_port + vehicle_id
    if not 1 <= port <= 65535:
        raise ConfigError(
            f"sitl.mavlink_base_port: {base_port} + vehicle {vehicle_id} is not a port"
        )
    return f"udpin://0.0.0.0:{port}"
