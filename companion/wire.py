"""The swarm's wire format: versioned binary messages and their validation (DESIGN.md §4).

One message is a fixed little-endian header followed by float64 values:

    ======  ====  =========  ===============================================================
    offset  size  field      meaning
    ======  ====  =========  ===============================================================
    0       4     magic      ``b"FCSW"`` (formation companion swarm)
    4       1     version    `VERSION`; a receiver rejects any other
    5       1     kind       `Kind`: PARAMS (the leader's s(t) or point vector), ESTIMATE (a
                             follower's s_hat_i), STATUS (health for the launcher)
    6       2     sender     vehicle id, 0 = leader, 1..N followers
    8       8     seq        per-sender sequence number, +1 per message
    16      8     stamp      the sender's time on the shared clock, s (the delay d_ij of eq. 7
                             is the receiver's time minus this)
    24      4     length     number of float64 values that follow
    28      8 n   payload    float64 values
    ======  ====  =========  ===============================================================

PARAMS and ESTIMATE carry the same layout (the estimator of eq. 17-18 runs coordinate by
coordinate on ŝ_i and s), whose length the receiver knows from the config (`Rules.payload_len`);
STATUS carries the fixed `StatusReport` fields.

`decode` checks what the bytes alone can tell (size, magic, version, kind, declared length,
finite values). `Validator` adds what a receiver knows: the expected length, who may send what,
the sender named by the key expression, the per-sender sequence (duplicates and reordering are
dropped) and the age of the stamp (not from the future beyond the skew tolerance, not older than
d̄ plus that tolerance). Every rejection is counted by reason, so nothing malformed reaches the
estimator and nothing is dropped silently. Pure: time arrives as an argument.
"""

from __future__ import annotations

import enum
import math
import struct
from collections import Counter
from dataclasses import dataclass, field, fields
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion.arrays import frozen_array
from companion.errors import TransportError

if TYPE_CHECKING:
    from companion.config import NetworkConfig

__all__ = [
    "HEADER",
    "MAGIC",
    "MAX_MESSAGE_BYTES",
    "MAX_SENDER",
    "MAX_SEQ",
    "MAX_VALUES",
    "REASONS",
    "STATUS_LENGTH",
    "VERSION",
    "Kind",
    "Message",
    "Rules",
    "StatusReport",
    "Validator",
    "WireError",
    "decode",
    "encode",
]

MAGIC = b"FCSW"
VERSION = 1
HEADER = struct.Struct("<4sBBHQdI")  # magic, version, kind, sender, seq, stamp, length
MAX_VALUES = 4096  # payload values; s(t) of 16 degree-12 3-D segments is ~650 (config caps)
MAX_MESSAGE_BYTES = HEADER.size + 8 * MAX_VALUES
MAX_SENDER = 0xFFFF
MAX_SEQ = 0xFFFF_FFFF_FFFF_FFFF

# Every reason a receiver may reject a message for, in the order the checks run (decode's
# checks first, then the validator's; bad_length comes from both).
REASONS = (
    "oversized",  # more bytes than MAX_MESSAGE_BYTES, or a declared length above MAX_VALUES
    "truncated",  # shorter than the header, or than the payload its header declares
    "bad_magic",
    "bad_version",
    "unknown_kind",
    "bad_length",  # bytes after the declared payload (decode), or not the layout's length
    "non_finite",  # NaN or infinity in the stamp or the payload
    "unknown_sender",  # sender id outside 0..N
    "sender_mismatch",  # the header's sender is not the one the key expression names
    "own_id",  # a message claiming to come from the receiver itself
    "wrong_kind",  # a kind this sender does not send here (a follower's PARAMS, ...)
    "bad_value",  # a STATUS field out of its range
    "future",  # stamp ahead of the receiver's clock by more than the skew tolerance
    "stale",  # older than d̄ + skew tolerance on arrival (late, or an old replay)
    "duplicate",  # the same seq again (a fresh replay, or a duplicate the network made)
    "out_of_order",  # an older seq than the newest accepted one (reordering)
)


class WireError(TransportError):
    """A message that cannot be decoded; `reason` is one of `REASONS`."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


class Kind(enum.IntEnum):
    """What a message carries."""

    PARAMS = 1  # the leader's signal s(t) (params mode) or its reference point (point mode)
    ESTIMATE = 2  # a follower's estimate ŝ_i, same layout as PARAMS
    STATUS = 3  # a companion's health for the launcher (`StatusReport`)


@dataclass(frozen=True, slots=True, eq=False)
class Message:
    """One decoded message; `payload` is read-only float64 (n,)."""

    kind: Kind
    sender: int  # 0 = leader, 1..N followers
    seq: int  # per-sender, increasing
    stamp: float  # s, sender's shared clock
    payload: NDArray[np.float64]  # (n,)

    def __post_init__(self) -> None:
        object.__setattr__(self, "kind", Kind(self.kind))
        object.__setattr__(self, "payload", frozen_array(self.payload, (None,)))


def encode(kind: Kind, sender: int, seq: int, stamp: float, payload: ArrayLike) -> bytes:
    """The bytes of one message. Raises ValueError for what no receiver would accept."""
    values = np.ascontiguousarray(payload, dtype="<f8")
    if values.ndim != 1:
        raise ValueError(f"payload: expected a 1-D vector, got shape {values.shape}")
    if values.size > MAX_VALUES:
        raise ValueError(f"payload: expected at most {MAX_VALUES} values, got {values.size}")
    if not (math.isfinite(stamp) and np.isfinite(values).all()):
        raise ValueError("stamp and payload must be finite")
    if not 0 <= sender <= MAX_SENDER:
        raise ValueError(f"sender: expected 0..{MAX_SENDER}, got {sender}")
    if not 0 <= seq <= MAX_SEQ:
        raise ValueError(f"seq: expected 0..{MAX_SEQ}, got {seq}")
    head = HEADER.pack(MAGIC, VERSION, int(Kind(kind)), sender, seq, float(stamp), values.size)
    return head + values.tobytes()


def decode(data: bytes) -> Message:
    """Parse one message, checking what the bytes alone can tell; raises `WireError`."""
    n_bytes = len(data)
    if n_bytes > MAX_MESSAGE_BYTES:
        raise WireError("oversized", f"{n_bytes} bytes > {MAX_MESSAGE_BYTES}")
    if n_bytes < HEADER.size:
        raise WireError("truncated", f"{n_bytes} bytes < the {HEADER.size}-byte header")
    magic, version, kind, sender, seq, stamp, length = HEADER.unpack_from(data)
    if magic != MAGIC:
        raise WireError("bad_magic", f"{magic!r}")
    if version != VERSION:
        raise WireError("bad_version", f"version {version}, expected {VERSION}")
    if kind not in Kind._value2member_map_:
        raise WireError("unknown_kind", f"kind {kind}")
    if length > MAX_VALUES:
        raise WireError("oversized", f"{length} values > {MAX_VALUES}")
    end = HEADER.size + 8 * length
    if n_bytes < end:
        raise WireError("truncated", f"{n_bytes} bytes < {end} for {length} values")
    if n_bytes > end:
        raise WireError("bad_length", f"{n_bytes - end} bytes after {length} values")
    values = np.frombuffer(data, dtype="<f8", count=length, offset=HEADER.size)
    if not (math.isfinite(stamp) and np.isfinite(values).all()):
        raise WireError("non_finite", "NaN or infinity in the stamp or the payload")
    return Message(Kind(kind), sender, seq, stamp, values)


# --- STATUS payload ---------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class StatusReport:
    """A companion's health as the launcher sees it (published on ``swarm/<name>/status/<id>``).

    Integers travel as float64 (exact below 2**53). `phase` is the companion's lifecycle code
    (`companion.lifecycle.Phase.code`), `error` a nonzero code once it failed. Position is the
    vehicle's scenario-frame NED position, m. `start_time_s` is the swarm start time the leader
    chose on the shared clock, 0 until it has chosen.
    """

    phase: int
    error: int = 0
    sent: int = 0
    accepted: int = 0
    rejected: int = 0
    deadline_misses: int = 0
    replans: int = 0
    x_m: float = 0.0
    y_m: float = 0.0
    z_m: float = 0.0
    start_time_s: float = 0.0

    def to_vector(self) -> NDArray[np.float64]:
        return np.array([float(getattr(self, f.name)) for f in fields(self)], dtype=np.float64)

    @classmethod
    def from_vector(cls, v: ArrayLike) -> StatusReport:
        """Inverse of `to_vector`; ValueError for a wrong length or out-of-range counters."""
        x = np.asarray(v, dtype=np.float64)
        if x.shape != (STATUS_LENGTH,):
            raise ValueError(f"status: expected {STATUS_LENGTH} values, got shape {x.shape}")
        if not np.isfinite(x).all():
            raise ValueError("status: expected finite values")
        kwargs: dict[str, float | int] = {}
        for f, value in zip(fields(cls), x, strict=True):
            if f.type in ("int", int):
                if value != round(value) or value < 0 or value >= 2.0**53:
                    raise ValueError(f"status.{f.name}: expected an integer >= 0, got {value!r}")
                kwargs[f.name] = int(value)
            else:
                kwargs[f.name] = float(value)
        return cls(**kwargs)  # type: ignore[arg-type]


STATUS_LENGTH = len(fields(StatusReport))


# --- receiver-side validation -----------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Rules:
    """What one receiver accepts.

    The stale limit is d̄ + skew tolerance: the router delays by at most d̄, and the clocks of two
    hosts may disagree by the tolerance either way (so the same tolerance that admits a stamp
    slightly in the future admits an age slightly above d̄). Status channels use ``inf``.
    """

    n_vehicles: int  # known senders are 0..n_vehicles-1
    payload_len: int  # values of PARAMS / ESTIMATE (the config's layout, point or params mode)
    max_age_s: float  # older on arrival -> stale
    skew_tolerance_s: float = 0.05  # a stamp this far ahead of the receiver's clock is fine
    kinds: frozenset[Kind] = frozenset({Kind.PARAMS, Kind.ESTIMATE})

    def __post_init__(self) -> None:
        if self.n_vehicles < 1:
            raise ValueError(f"n_vehicles: expected >= 1, got {self.n_vehicles}")
        if not 0 <= self.payload_len <= MAX_VALUES:
            raise ValueError(f"payload_len: expected 0..{MAX_VALUES}, got {self.payload_len}")
        if not self.max_age_s >= 0:
            raise ValueError(f"max_age_s: expected >= 0, got {self.max_age_s}")
        if not self.skew_tolerance_s >= 0:
            raise ValueError(f"skew_tolerance_s: expected >= 0, got {self.skew_tolerance_s}")
        object.__setattr__(self, "kinds", frozenset(Kind(k) for k in self.kinds))

    @classmethod
    def for_data(cls, net: NetworkConfig, n_vehicles: int, payload_len: int) -> Rules:
        """Rules for the s(t) / ŝ_i channel of a scenario."""
        return cls(
            n_vehicles,
            payload_len,
            net.delay_max_s + net.skew_tolerance_s,
            net.skew_tolerance_s,
        )

    @classmethod
    def for_status(cls, n_vehicles: int, skew_tolerance_s: float = 0.05) -> Rules:
        """Rules for the status channel: any age (the launcher wants the last word)."""
        return cls(n_vehicles, 0, math.inf, skew_tolerance_s, frozenset({Kind.STATUS}))

    def expected_length(self, kind: Kind) -> int:
        return STATUS_LENGTH if kind is Kind.STATUS else self.payload_len

    def sender_may_send(self, sender: int, kind: Kind) -> bool:
        """PARAMS only from the leader, ESTIMATE only from followers, STATUS from anyone."""
        if kind not in self.kinds:
            return False
        if kind is Kind.PARAMS:
            return sender == 0
        if kind is Kind.ESTIMATE:
            return sender != 0
        return True


@dataclass
class Validator:
    """One receiver's gatekeeper: decodes, checks and counts; holds the newest seq per sender.

    A sender that restarts begins its sequence again; its messages are told from replays by their
    stamps: a lower seq whose stamp is newer than the last accepted one by more than the stale
    limit cannot be a replay (a replay carries an old stamp) and restarts that sender's sequence.
    """

    rules: Rules
    receiver: int | None = None  # the receiving vehicle's id: nobody else may use it
    accepted: int = 0
    restarts: int = 0
    rejected: Counter[str] = field(default_factory=Counter)
    _last_seq: dict[int, int] = field(default_factory=dict)
    _last_stamp: dict[int, float] = field(default_factory=dict)

    def check(self, data: bytes, now: float, key_sender: int | None = None) -> Message | None:
        """The message if it is acceptable at time `now` (s, shared clock), else None.

        `key_sender` is the sender the key expression names (``.../rx/<me>/<sender>`` or
        ``.../tx/<sender>``); None skips that check. A rejection increments `rejected[reason]`.
        """
        try:
            msg = decode(data)
        except WireError as exc:
            self.rejected[exc.reason] += 1
            return None
        reason = self._reason(msg, now, key_sender)
        if reason is not None:
            self.rejected[reason] += 1
            return None
        self._last_seq[msg.sender] = msg.seq
        self._last_stamp[msg.sender] = msg.stamp
        self.accepted += 1
        return msg

    def _reason(self, msg: Message, now: float, key_sender: int | None) -> str | None:
        r = self.rules
        if not 0 <= msg.sender < r.n_vehicles:
            return "unknown_sender"
        if key_sender is not None and key_sender != msg.sender:
            return "sender_mismatch"
        if msg.sender == self.receiver:
            return "own_id"
        if not r.sender_may_send(msg.sender, msg.kind):
            return "wrong_kind"
        if len(msg.payload) != r.expected_length(msg.kind):
            return "bad_length"
        if msg.kind is Kind.STATUS:
            try:
                StatusReport.from_vector(msg.payload)
            except ValueError:
                return "bad_value"
        if msg.stamp > now + r.skew_tolerance_s:
            return "future"
        if now - msg.stamp > r.max_age_s:
            return "stale"
        last = self._last_seq.get(msg.sender)
        if last is not None and msg.seq <= last:
            if msg.stamp > self._last_stamp[msg.sender] + r.max_age_s:
                self.restarts += 1  # the sender restarted its sequence: accept from here on
            else:
                return "duplicate" if msg.seq == last else "out_of_order"
        return None

    @property
    def rejected_total(self) -> int:
        return sum(self.rejected.values())

    def counts(self) -> dict[str, int]:
        """Rejections by reason (only reasons that occurred), for stats and run folders."""
        return {k: int(v) for k, v in sorted(self.rejected.items()) if v}
