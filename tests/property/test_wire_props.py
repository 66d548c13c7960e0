"""Invariants of the wire format (hypothesis): round trips, robustness, monotone acceptance."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from companion.wire import (
    HEADER,
    MAX_SENDER,
    MAX_SEQ,
    REASONS,
    Kind,
    Rules,
    Validator,
    WireError,
    decode,
    encode,
)

finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
payloads = arrays(np.float64, st.integers(0, 64), elements=finite)
kinds = st.sampled_from(list(Kind))


@given(
    kind=kinds,
    sender=st.integers(0, MAX_SENDER),
    seq=st.integers(0, MAX_SEQ),
    stamp=finite,
    payload=payloads,
)
def test_decode_inverts_encode(
    kind: Kind, sender: int, seq: int, stamp: float, payload: np.ndarray
) -> None:
    data = encode(kind, sender, seq, stamp, payload)
    assert len(data) == HEADER.size + 8 * payload.size
    m = decode(data)
    assert (m.kind, m.sender, m.seq) == (kind, sender, seq)
    assert np.float64(m.stamp).tobytes() == np.float64(stamp).tobytes()  # bit for bit
    assert m.payload.tobytes() == payload.astype("<f8").tobytes()


@given(st.binary(max_size=400))
def test_random_bytes_decode_or_fail_with_a_known_reason(data: bytes) -> None:
    try:
        m = decode(data)
    except WireError as exc:
        assert exc.reason in REASONS
    else:  # random bytes that happen to be a well-formed message must round-trip
        assert encode(m.kind, m.sender, m.seq, m.stamp, m.payload) == data


@given(
    data=st.binary(min_size=1, max_size=200),
    position=st.integers(0, HEADER.size - 1),
    payload=payloads,
)
def test_corrupted_messages_are_rejected_or_decoded_consistently(
    data: bytes, position: int, payload: np.ndarray
) -> None:
    """Overwriting header bytes never crashes the validator; it accepts or counts a reason."""
    good = bytearray(encode(Kind.ESTIMATE, 2, 7, 100.0, payload))
    good[position] ^= data[0] or 1
    v = Validator(Rules(5, payload.size, 0.15), receiver=1)
    out = v.check(bytes(good), 100.0, 2)
    assert (out is None) == (v.rejected_total == 1)
    assert set(v.counts()) <= set(REASONS)


@settings(max_examples=60)
@given(
    events=st.lists(
        st.tuples(st.integers(1, 4), st.integers(0, 30), st.floats(-0.3, 0.3)),
        max_size=60,
    )
)
def test_accepted_sequences_increase_per_sender(events: list[tuple[int, int, float]]) -> None:
    """Whatever order, duplicates or ages arrive in, each sender's accepted seqs increase and
    every message is either accepted or counted once."""
    rules = Rules(5, 3, max_age_s=0.15, skew_tolerance_s=0.05)
    v = Validator(rules, receiver=0)
    accepted: dict[int, list[int]] = {}
    last_stamp: dict[int, float] = {}
    now = 1000.0
    for sender, seq, age in events:
        now += 0.01
        restarts = v.restarts
        m = v.check(encode(Kind.ESTIMATE, sender, seq, now - age, np.zeros(3)), now, sender)
        if m is not None:
            assert -rules.skew_tolerance_s <= age <= rules.max_age_s
            if v.restarts > restarts:  # a restart: a newer stamp, so a new sequence begins
                assert m.stamp > last_stamp[sender] + rules.max_age_s
                accepted[sender] = []
            accepted.setdefault(sender, []).append(m.seq)
            last_stamp[sender] = m.stamp
    for seqs in accepted.values():
        assert all(a < b for a, b in zip(seqs, seqs[1:]))
    assert v.accepted + v.rejected_total == len(events)
