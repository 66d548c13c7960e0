"""Wire format (companion.wire): layout, decoding errors, receiver validation by reason."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest

from companion.errors import TransportError
from companion.wire import (
    HEADER,
    MAGIC,
    MAX_MESSAGE_BYTES,
    MAX_VALUES,
    REASONS,
    STATUS_LENGTH,
    VERSION,
    Kind,
    Message,
    Rules,
    StatusReport,
    Validator,
    WireError,
    decode,
    encode,
)

N_VEHICLES = 5
LEN = 9  # point-mode signal of a planar scenario
RULES = Rules(N_VEHICLES, LEN, max_age_s=0.15, skew_tolerance_s=0.05)
T = 1_000.0


def raw(
    kind: int = 1,
    sender: int = 0,
    seq: int = 1,
    stamp: float = T,
    values: list[float] | None = None,
    *,
    magic: bytes = MAGIC,
    version: int = VERSION,
    length: int | None = None,
) -> bytes:
    """Bytes built field by field, bypassing `encode`'s checks (malformed input)."""
    vals = [0.5] * LEN if values is None else values
    n = len(vals) if length is None else length
    return HEADER.pack(magic, version, kind, sender, seq, stamp, n) + struct.pack(
        f"<{len(vals)}d", *vals
    )


def msg(sender: int = 0, seq: int = 1, stamp: float = T, kind: Kind | None = None) -> bytes:
    k = kind if kind is not None else (Kind.PARAMS if sender == 0 else Kind.ESTIMATE)
    return encode(k, sender, seq, stamp, np.arange(LEN, dtype=float))


def rejected(v: Validator, data: bytes, now: float = T, key_sender: int | None = None) -> str:
    """The single reason `data` is rejected for (fails if accepted)."""
    before = dict(v.rejected)
    assert v.check(data, now, key_sender) is None
    diff = {k: n - before.get(k, 0) for k, n in v.rejected.items() if n != before.get(k, 0)}
    assert len(diff) == 1 and next(iter(diff.values())) == 1, diff
    return next(iter(diff))


# --- layout ------------------------------------------------------------------------------------


def test_header_layout_matches_the_documented_offsets() -> None:
    data = encode(Kind.ESTIMATE, 3, 0x0102030405060708, 12.5, [1.0, -2.0])
    assert HEADER.size == 28 and len(data) == 28 + 16
    assert data[0:4] == b"FCSW"
    assert data[4] == VERSION and data[5] == Kind.ESTIMATE
    assert struct.unpack_from("<H", data, 6)[0] == 3
    assert struct.unpack_from("<Q", data, 8)[0] == 0x0102030405060708
    assert struct.unpack_from("<d", data, 16)[0] == 12.5
    assert struct.unpack_from("<I", data, 24)[0] == 2
    assert struct.unpack_from("<2d", data, 28) == (1.0, -2.0)


def test_round_trip_gives_back_every_field() -> None:
    payload = np.array([0.0, -0.0, 1e-300, -3.5, 1e300])
    m = decode(encode(Kind.PARAMS, 0, 42, 1.7e9 + 0.123456, payload))
    assert (m.kind, m.sender, m.seq, m.stamp) == (Kind.PARAMS, 0, 42, 1.7e9 + 0.123456)
    np.testing.assert_array_equal(m.payload, payload)
    assert math.copysign(1.0, m.payload[1]) == -1.0  # -0.0 survives bit for bit
    assert not m.payload.flags.writeable


def test_message_is_frozen() -> None:
    m = Message(Kind.STATUS, 2, 1, 0.0, np.zeros(3))
    with pytest.raises(AttributeError):
        m.seq = 3  # type: ignore[misc]
    with pytest.raises(ValueError):
        m.payload[0] = 1.0


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"payload": [math.nan]}, "finite"),
        ({"stamp": math.inf}, "finite"),
        ({"payload": np.zeros((2, 2))}, "1-D"),
        ({"payload": np.zeros(MAX_VALUES + 1)}, "at most"),
        ({"sender": -1}, "sender"),
        ({"sender": 70_000}, "sender"),
        ({"seq": -1}, "seq"),
        ({"seq": 2**64}, "seq"),
    ],
)
def test_encode_refuses_what_no_receiver_accepts(kwargs: dict, match: str) -> None:
    args = {"kind": Kind.PARAMS, "sender": 0, "seq": 1, "stamp": 0.0, "payload": [1.0]}
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        encode(**args)


# --- decode: what the bytes alone tell ---------------------------------------------------------


@pytest.mark.parametrize(
    ("data", "reason"),
    [
        (b"", "truncated"),
        (raw()[: HEADER.size - 1], "truncated"),
        (raw()[:-1], "truncated"),
        (raw(length=LEN + 1), "truncated"),
        (raw(length=LEN - 1), "bad_length"),
        (raw() + b"\x00", "bad_length"),
        (raw(magic=b"FCSX"), "bad_magic"),
        (b"\x00" * 64, "bad_magic"),
        (raw(version=VERSION + 1), "bad_version"),
        (raw(kind=0), "unknown_kind"),
        (raw(kind=99), "unknown_kind"),
        (raw(values=[0.0] * 8 + [math.nan]), "non_finite"),
        (raw(values=[-math.inf] + [0.0] * 8), "non_finite"),
        (raw(stamp=math.nan), "non_finite"),
        (raw(length=MAX_VALUES + 1), "oversized"),
        (b"\x00" * (MAX_MESSAGE_BYTES + 1), "oversized"),
        (raw(values=[0.0] * (MAX_VALUES + 1)), "oversized"),
    ],
    ids=lambda x: x if isinstance(x, str) else None,
)
def test_decode_rejects_with_a_reason(data: bytes, reason: str) -> None:
    with pytest.raises(WireError) as info:
        decode(data)
    assert info.value.reason == reason
    assert reason in REASONS
    assert isinstance(info.value, TransportError)


def test_largest_message_decodes() -> None:
    data = encode(Kind.PARAMS, 0, 1, 0.0, np.ones(MAX_VALUES))
    assert len(data) == MAX_MESSAGE_BYTES
    assert decode(data).payload.size == MAX_VALUES


# --- validation: what the receiver knows ------------------------------------------------------


def test_valid_messages_are_accepted_and_counted() -> None:
    v = Validator(RULES)
    assert v.check(msg(0, 1), T, 0) is not None
    assert v.check(msg(2, 1), T, 2) is not None
    assert v.check(msg(0, 2), T + 0.01, None) is not None  # key check skipped
    assert v.accepted == 3 and v.rejected_total == 0 and v.counts() == {}


@pytest.mark.parametrize(
    ("data", "key", "reason"),
    [
        (encode(Kind.PARAMS, 0, 1, T, np.zeros(LEN + 1)), 0, "bad_length"),
        (encode(Kind.ESTIMATE, 2, 1, T, np.zeros(LEN - 1)), 2, "bad_length"),
        (msg(N_VEHICLES), N_VEHICLES, "unknown_sender"),
        (msg(60_000), 60_000, "unknown_sender"),
        (msg(2), 3, "sender_mismatch"),  # spoofed: header says 2, the key says 3
        (msg(2), -1, "sender_mismatch"),  # the key names no vehicle
        (msg(1), 1, "own_id"),  # the receiver is vehicle 1
        (msg(1, kind=Kind.PARAMS), 1, "own_id"),
        (msg(3, kind=Kind.PARAMS), 3, "wrong_kind"),  # only the leader sends s(t)
        (msg(0, kind=Kind.ESTIMATE), 0, "wrong_kind"),
        (encode(Kind.STATUS, 2, 1, T, np.zeros(STATUS_LENGTH)), 2, "wrong_kind"),
        (msg(0, stamp=T + 0.0501), 0, "future"),
        (msg(0, stamp=T - 0.1501), 0, "stale"),
    ],
    ids=lambda x: x if isinstance(x, str) else None,
)
def test_validator_rejects_by_reason(data: bytes, key: int, reason: str) -> None:
    """Receiver 1 judges every case; each one breaks exactly one rule."""
    v = Validator(RULES, receiver=1)
    assert rejected(v, data, T, key) == reason
    assert v.accepted == 0
    assert reason in REASONS


def test_age_limits_are_inclusive() -> None:
    v = Validator(RULES)
    assert v.check(msg(0, 1, stamp=T - 0.15), T, 0) is not None  # exactly d_bar + tolerance
    assert v.check(msg(0, 2, stamp=T + 0.05), T, 0) is not None  # exactly the skew tolerance


def test_duplicates_and_reordering_are_dropped() -> None:
    v = Validator(RULES)
    assert v.check(msg(0, 5), T, 0) is not None
    assert rejected(v, msg(0, 5), T + 0.01, 0) == "duplicate"
    assert rejected(v, msg(0, 4, stamp=T - 0.01), T + 0.01, 0) == "out_of_order"
    assert v.check(msg(0, 6, stamp=T + 0.01), T + 0.01, 0) is not None
    # Sequences are per sender: follower 2 starts at 1 regardless of the leader's.
    assert v.check(msg(2, 1), T + 0.01, 2) is not None
    assert v.counts() == {"duplicate": 1, "out_of_order": 1}


def test_a_replay_is_rejected_fresh_or_old() -> None:
    v = Validator(RULES)
    first = msg(0, 1)
    assert v.check(first, T, 0) is not None
    assert rejected(v, first, T + 0.05, 0) == "duplicate"  # replayed within the age limit
    assert rejected(v, first, T + 5.0, 0) == "stale"  # replayed later: its stamp gives it away


def test_restarted_sender_is_accepted_again() -> None:
    v = Validator(RULES)
    assert v.check(msg(2, 500), T, 2) is not None
    # The companion restarted: seq 1 again, but stamped well after its last message.
    later = T + RULES.max_age_s + 0.01
    assert v.check(msg(2, 1, stamp=later), later, 2) is not None
    assert v.restarts == 1
    assert v.check(msg(2, 2, stamp=later), later, 2) is not None
    # A lower seq that is not newer by more than the stale limit stays out of order.
    assert rejected(v, msg(2, 1, stamp=later + 0.1), later + 0.1, 2) == "out_of_order"
    assert v.restarts == 1


def test_rejected_messages_do_not_move_the_sequence() -> None:
    v = Validator(RULES, receiver=1)
    assert rejected(v, msg(0, 100, stamp=T + 1.0), T, 0) == "future"
    assert v.check(msg(0, 2), T, 0) is not None  # the future message set no high-water mark


def test_status_channel_rules() -> None:
    v = Validator(Rules.for_status(N_VEHICLES), receiver=None)
    report = StatusReport(phase=6, sent=10, x_m=1.5, start_time_s=T)
    ok = encode(Kind.STATUS, 3, 1, T - 3600.0, report.to_vector())  # old but still the last word
    assert v.check(ok, T, 3) is not None
    bad = report.to_vector()
    bad[2] = -1.0  # a negative counter
    assert rejected(v, encode(Kind.STATUS, 3, 2, T, bad), T, 3) == "bad_value"
    bad[2] = 0.5  # a fractional counter
    assert rejected(v, encode(Kind.STATUS, 3, 3, T, bad), T, 3) == "bad_value"
    assert rejected(v, msg(0), T, 0) == "wrong_kind"  # data on the status channel


def test_status_report_round_trip_and_errors() -> None:
    r = StatusReport(
        phase=4,
        error=0,
        sent=7,
        accepted=6,
        rejected=1,
        deadline_misses=2,
        replans=3,
        x_m=1.0,
        y_m=-2.0,
        z_m=-2.5,
        start_time_s=1.7e9,
    )
    v = r.to_vector()
    assert v.shape == (STATUS_LENGTH,)
    assert StatusReport.from_vector(v) == r
    with pytest.raises(ValueError, match="expected"):
        StatusReport.from_vector(v[:-1])
    v[0] = math.nan
    with pytest.raises(ValueError, match="finite"):
        StatusReport.from_vector(v)


def test_rules_from_config(paper_config) -> None:
    net = paper_config.network
    r = Rules.for_data(net, paper_config.n_followers + 1, LEN)
    assert r.max_age_s == pytest.approx(net.delay_max_s + net.skew_tolerance_s)
    assert r.skew_tolerance_s == net.skew_tolerance_s
    assert r.n_vehicles == 5 and r.kinds == frozenset({Kind.PARAMS, Kind.ESTIMATE})
    with pytest.raises(ValueError, match="n_vehicles"):
        Rules(0, LEN, 0.1)
    with pytest.raises(ValueError, match="payload_len"):
        Rules(3, MAX_VALUES + 1, 0.1)
    with pytest.raises(ValueError, match="max_age_s"):
        Rules(3, LEN, -0.1)


def test_garbage_never_raises() -> None:
    rng = np.random.default_rng(0)
    v = Validator(RULES, receiver=1)
    blobs = [rng.bytes(int(n)) for n in rng.integers(0, 200, size=300)]
    # Headers that are valid up to a point, then random.
    blobs += [MAGIC + bytes([VERSION]) + rng.bytes(int(n)) for n in rng.integers(0, 120, 300)]
    for b in blobs:
        assert v.check(b, T, 0) is None
    assert v.rejected_total == len(blobs)
    assert set(v.counts()) <= set(REASONS)
