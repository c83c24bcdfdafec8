"""Hostile bytes against every decoder: ``decode`` refuses with MessageError or returns a
message of the kind asked for, never anything else, over 10,000 seeded mutations of real
messages of every kind a process subscribes to (StepInput and Control for the agents,
Outgoing and StepReport for the world)."""

from __future__ import annotations

import numpy as np
import pytest
from message_util import random_condensed_map

from common.messages import (
    SCHEMA_VERSION,
    Array,
    Control,
    MapMessage,
    MessageError,
    Metrics,
    NeighborhoodLandmark,
    NeighborhoodMap,
    Odometry,
    Outgoing,
    StepInput,
    StepReport,
    decode,
    encode,
)

V = SCHEMA_VERSION
CASES = 10_000


def _messages() -> list[tuple[type, bytes]]:
    """One real message of each subscribed kind, with every optional part filled."""
    own, relayed = random_condensed_map(1, 3, 0), random_condensed_map(4, 2, 1)
    si = StepInput(
        v=V, robot=1, step=5,
        odometry=Odometry(dx=0.3, dy=0.01, dtheta=0.05, sigma_xy=0.05, sigma_theta=0.01,
                          sigma_y=0.02),
        measurements=Array.of(np.array([[0.1, 2.0], [-0.4, 3.5], [0.2, 1.1]])),
        sigma_bearing=0.02, sigma_range=0.05, contacts=[0, 4],
        delivered=[MapMessage(sender=4, to=1, step=4, maps=[relayed])],
        landmark_ids=Array.of([3, 9, 3], "<i8"), start=[1.0, 2.0, 0.5],
        frames=Array.of([0, 0, 1], "<i8"))
    out = Outgoing.of(1, 5, [(2, [own, relayed]), (4, [own])])
    nb = NeighborhoodMap.of([
        NeighborhoodLandmark(members=[(1, 0), (4, 1)], xy=(1.0, 2.0), cov=(0.1, 0.0, 0.0, 0.1)),
        NeighborhoodLandmark(members=[(1, 2)], xy=(3.0, -1.0), cov=(0.2, 0.01, 0.01, 0.3))])
    rep = StepReport(
        v=V, robot=1, step=5, metrics=Metrics(local_landmarks=3),
        associations=Array.of([0, 2, -1], "<i8"), local_ids=Array.of([0, 1, 2], "<i8"),
        local_xy=Array.of(np.ones((3, 2))), neighborhood=nb, pose=(1.0, 2.0, 0.3),
        relabels=Array.of([[4, 0, 2]], "<i8"))
    ctl = Control(v=V, command="stop", run="r1")
    return [(StepInput, encode(si)), (Outgoing, encode(out)), (StepReport, encode(rep)),
            (Control, encode(ctl))]


def _mutate(rng: np.random.Generator, data: bytes) -> bytes:
    """One seeded damage: flipped bytes, a truncation, inserted bytes, a run of invalid
    MessagePack markers, a duplicated slice, or a few of these at once."""
    b = bytearray(data)
    for _ in range(int(rng.integers(1, 4))):
        op = int(rng.integers(6))
        i = int(rng.integers(len(b))) if b else 0
        if op == 0 and b:
            b[i] ^= 1 << int(rng.integers(8))
        elif op == 1 and b:
            b[i] = int(rng.integers(256))
        elif op == 2:
            del b[i:]
        elif op == 3:
            b[i:i] = rng.bytes(int(rng.integers(1, 8)))
        elif op == 4 and b:
            b[i] = int(rng.choice([0xC1, 0xFF, 0xDC, 0xDD, 0xDE, 0xDF, 0xC4, 0xD9]))
        elif b:
            j = int(rng.integers(i, len(b) + 1))
            b[i:i] = b[i:j][:64]
    return bytes(b)


def test_the_probe_of_issue_31_is_refused_not_raised():
    """4 bytes, a map whose key is the invalid UTF-8 byte 0xff: every decoder refuses them
    (msgspec alone raises UnicodeDecodeError, which a receiver catching MessageError dies of)."""
    for kind in (StepInput, Outgoing, StepReport, Control):
        with pytest.raises(MessageError, match="undecodable"):
            decode(bytes([0x81, 0xA1, 0xFF, 0x00]), kind)


def test_mutated_real_messages_are_refused_or_decoded_never_raise():
    msgs = _messages()
    for kind, data in msgs:
        assert isinstance(decode(data, kind), kind)  # the originals are valid
    rng = np.random.default_rng(31)
    refused = decoded = 0
    for case in range(CASES):
        kind, data = msgs[case % len(msgs)]
        bad = _mutate(rng, data)
        try:
            msg = decode(bad, kind, max_bytes=1 << 20)
        except MessageError:
            refused += 1
            continue
        assert isinstance(msg, kind)
        decoded += 1
    # Most damage is caught; some (a flipped bit inside a float) is a valid message still.
    assert refused > 0.5 * CASES and decoded > 0, (refused, decoded)
