"""The codec: round trips are exact, every malformed input is rejected with a reason."""

import msgspec
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from message_util import random_condensed_map

from common.messages import (
    EMPTY_NEIGHBORHOOD,
    SCHEMA_VERSION,
    Array,
    MapMessage,
    MapRef,
    MessageError,
    Metrics,
    Odometry,
    Outgoing,
    StepInput,
    StepReport,
    decode,
    encode,
    pack_upper,
    unpack_upper,
)


def _outgoing(robot=1):
    own, relayed = random_condensed_map(robot), random_condensed_map(4, 2)
    return Outgoing.of(robot, 3, [(2, [own, relayed]), (5, [own])])


def test_round_trip_is_exact():
    out = _outgoing()
    back = decode(encode(out), Outgoing, robot=1)
    assert back == out
    h = unpack_upper(back.maps[0].information_upper.numpy(), 6)
    assert np.allclose(h, h.T)


def test_outgoing_carries_each_map_once_and_delivers_every_message():
    """Two contacts get the own map: it travels once; each contact's MapMessage is the
    one it would have had alone (sender, step, its maps in order)."""
    own, relayed = random_condensed_map(1), random_condensed_map(4, 2)
    out = decode(encode(Outgoing.of(1, 3, [(2, [own, relayed]), (5, [own]), (6, [])])),
                 Outgoing, robot=1)
    assert len(out.maps) == 2
    assert out.map_messages() == [
        MapMessage(sender=1, to=2, step=3, maps=[own, relayed]),
        MapMessage(sender=1, to=5, step=3, maps=[own]),
        MapMessage(sender=1, to=6, step=3, maps=[]),
    ]


@given(st.integers(1, 12), st.integers(0, 10_000))
@settings(max_examples=30, deadline=None)
def test_pack_unpack_upper(m, seed):
    a = np.random.default_rng(seed).normal(size=(m, m))
    h = a + a.T
    assert np.array_equal(unpack_upper(pack_upper(h), m), h)


def _raw(msg):
    return msgspec.to_builtins(msg)


BAD_CASES = {
    "garbage": b"\x93\xff\x00garbage",
    "truncated": encode(_outgoing())[:-7],
    "empty": b"",
    "wrong version": encode(_outgoing()).replace(
        b"\xa1v" + bytes([SCHEMA_VERSION]), b"\xa1v\x63", 1),
    "huge length claim": b"\xdb\xff\xff\xff\xff",
}


@pytest.mark.parametrize("name", sorted(BAD_CASES))
def test_malformed_rejected(name):
    with pytest.raises(MessageError):
        decode(BAD_CASES[name], Outgoing, robot=1)


def test_spoofed_sender_rejected():
    # The messages' sender is the Outgoing's robot, which must be the key's.
    with pytest.raises(MessageError, match="does not match key robot"):
        decode(encode(_outgoing(robot=1)), Outgoing, robot=2)


@pytest.mark.parametrize("index", [2, -1, 10**6])
def test_a_message_naming_a_map_it_does_not_carry_is_rejected(index):
    out = _outgoing()
    forged = msgspec.structs.replace(out, messages=[MapRef(to=2, maps=[0, index])])
    with pytest.raises(MessageError, match=r"Outgoing.messages\[0\].maps: index"):
        decode(encode(forged), Outgoing, robot=1)


def test_oversize_rejected():
    data = encode(_outgoing())
    with pytest.raises(MessageError, match="cap"):
        decode(data, Outgoing, robot=1, max_bytes=len(data) - 1)


def test_unknown_field_rejected():
    raw = _raw(_outgoing())
    raw["extra"] = 1
    with pytest.raises(MessageError):
        decode(msgspec.msgpack.encode(raw), Outgoing, robot=1)


def test_bad_arrays_rejected():
    cm = random_condensed_map()
    bad_shape = msgspec.structs.replace(
        cm, lin_point=Array(dtype="<f8", shape=(3, 3), data=cm.lin_point.data)
    )
    nan = msgspec.structs.replace(cm, information_vector=Array.of(np.full(6, np.nan)))
    wrong_dim = msgspec.structs.replace(cm, information_vector=Array.of(np.zeros(5)))
    bad_dtype = msgspec.structs.replace(cm, lin_point=Array(dtype="|O", shape=(1,), data=b"x"))
    for bad in (bad_shape, nan, wrong_dim, bad_dtype):
        msg = Outgoing(v=SCHEMA_VERSION, robot=1, step=0, maps=[bad],
                       messages=[MapRef(to=2, maps=[0])])
        with pytest.raises(MessageError):
            decode(encode(msg), Outgoing, robot=1)


def test_wrong_type_rejected():
    raw = _raw(_outgoing())
    raw["step"] = "three"
    with pytest.raises(MessageError, match="step"):
        decode(msgspec.msgpack.encode(raw), Outgoing, robot=1)


def test_step_input_and_report_round_trip():
    si = StepInput(
        v=SCHEMA_VERSION, robot=0, step=0, odometry=None,
        measurements=Array.of(np.zeros((2, 2))), sigma_bearing=0.02, sigma_range=0.05,
        contacts=[1], delivered=[], landmark_ids=Array.of([3, 4], "<i8"),
    )
    assert decode(encode(si), StepInput, robot=0) == si
    with pytest.raises(MessageError, match="one id per measurement"):
        decode(encode(msgspec.structs.replace(si, landmark_ids=Array.of([3], "<i8"))),
               StepInput, robot=0)
    framed = msgspec.structs.replace(si, frames=Array.of([0, 1], "<i8"))
    assert decode(encode(framed), StepInput, robot=0) == framed
    for bad, why in (([0], "one integer per measurement"), ([0.0, 1.0], "one integer"),
                     ([0, -1], "frame indices"), ([0, 70000], "frame indices")):
        dtype = "<f8" if isinstance(bad[0], float) else "<i8"
        with pytest.raises(MessageError, match=why):
            decode(encode(msgspec.structs.replace(si, frames=Array.of(bad, dtype))),
                   StepInput, robot=0)
    # Odometry: per-axis sigmas; the lateral one is left out of the bytes when not given.
    odo = Odometry(dx=0.1, dy=0.0, dtheta=0.0, sigma_xy=0.01, sigma_theta=0.002)
    assert odo.sigmas() == (0.01, 0.01, 0.002) and b"sigma_y" not in encode(odo)
    lateral = msgspec.structs.replace(odo, sigma_y=0.002)
    assert lateral.sigmas() == (0.01, 0.002, 0.002)
    moved = msgspec.structs.replace(si, step=1, odometry=lateral)
    assert decode(encode(moved), StepInput, robot=0).odometry == lateral
    rep = StepReport(
        v=SCHEMA_VERSION, robot=0, step=0, metrics=Metrics(local_landmarks=2),
        associations=Array.of([0, 1], "<i8"), local_ids=Array.of([0, 1], "<i8"),
        local_xy=Array.of(np.ones((2, 2))), neighborhood=EMPTY_NEIGHBORHOOD,
    )
    assert decode(encode(rep), StepReport, robot=0) == rep
    with pytest.raises(MessageError):
        decode(encode(rep), StepInput, robot=0)


def test_non_finite_neighborhood_landmark_rejected():
    from common.messages import NeighborhoodLandmark, NeighborhoodMap

    good = [NeighborhoodLandmark(members=[(0, i)], xy=(1.0, 2.0), cov=(1.0, 0.0, 0.0, 1.0))
            for i in range(3)]
    bad = NeighborhoodLandmark(members=[(0, 9)], xy=(1.0, 2.0),
                               cov=(1.0, float("inf"), 0.0, 1.0))
    rep = StepReport(
        v=SCHEMA_VERSION, robot=0, step=0, metrics=Metrics(),
        associations=Array.of([0], "<i8"), local_ids=Array.of([0], "<i8"),
        local_xy=Array.of(np.ones((1, 2))), neighborhood=NeighborhoodMap.of(good),
    )
    back = decode(encode(rep), StepReport, robot=0)
    assert back == rep and back.neighborhood.landmarks() == good
    with pytest.raises(MessageError, match=r"neighborhood\.cov: non-finite"):
        decode(encode(msgspec.structs.replace(rep, neighborhood=NeighborhoodMap.of(
            good + [bad]))), StepReport, robot=0)


@pytest.mark.parametrize("xy, cov, members, why", [
    (np.zeros((2, 2)), np.zeros((3, 4)), [[0, 0, 0]], r"neighborhood\.cov: expected shape"),
    (np.zeros((2, 3)), np.zeros((2, 4)), [[0, 0, 0]], r"neighborhood\.xy: expected shape"),
    (np.zeros((2, 2)), np.zeros((2, 4)), [[0, 0]], r"neighborhood\.members: expected"),
    (np.zeros((2, 2)), np.zeros((2, 4)), [[2, 0, 0]], r"neighborhood\.members: landmark rows"),
    (np.zeros((2, 2)), np.zeros((2, 4)), [[-1, 0, 0]], r"neighborhood\.members: landmark rows"),
    (np.zeros((2, 2)), np.zeros((2, 4)), [[1, 0, 0], [0, 1, 0]],
     r"neighborhood\.members: landmark rows"),
])
def test_a_neighborhood_of_inconsistent_columns_is_rejected(xy, cov, members, why):
    """Every column the scorer indexes by landmark row is checked against the rows."""
    from common.messages import NeighborhoodMap

    nb = NeighborhoodMap(xy=Array.of(xy), cov=Array.of(cov),
                         members=Array.of(np.asarray(members, np.int64), "<i8"))
    rep = StepReport(
        v=SCHEMA_VERSION, robot=0, step=0, metrics=Metrics(),
        associations=Array.of([0], "<i8"), local_ids=Array.of([0], "<i8"),
        local_xy=Array.of(np.ones((1, 2))), neighborhood=nb,
    )
    with pytest.raises(MessageError, match=why):
        decode(encode(rep), StepReport, robot=0)


def test_degenerate_shapes_rejected_not_crashing():
    for shape in [(0, 2**63), (0, 2**40), (1, 1, 1, 1, 1), (-1,)]:
        with pytest.raises(MessageError):
            Array(dtype="<f8", shape=shape, data=b"").numpy()


@pytest.mark.parametrize("field, value, path", [
    ("transforms", [(1, 0.5, float("nan"), 0.1)], r"StepReport\.transforms\[0\]\[2\]"),
    ("pose", (0.0, float("inf"), 0.0), r"StepReport\.pose\[1\]"),
    ("metrics", Metrics(local_time_s=float("-inf")), r"StepReport\.metrics\.local_time_s"),
])
def test_a_non_finite_number_is_named_by_its_path(field, value, path):
    """The checks skip integers and whole lists of finite numbers at once; a non-finite
    one is still found and named where it sits."""
    rep = StepReport(
        v=SCHEMA_VERSION, robot=0, step=0, metrics=Metrics(),
        associations=Array.of([0], "<i8"), local_ids=Array.of([0], "<i8"),
        local_xy=Array.of(np.ones((1, 2))), neighborhood=EMPTY_NEIGHBORHOOD,
        transforms=[(1, 0.5, 0.2, 0.1)], pose=(0.0, 1.0, 0.0),
    )
    assert decode(encode(rep), StepReport, robot=0) == rep
    with pytest.raises(MessageError, match=path + ": non-finite value"):
        decode(encode(msgspec.structs.replace(rep, **{field: value})), StepReport, robot=0)


def test_impossible_but_finite_values_are_refused_at_decode():
    """Issue 31's probes that used to pass decode and raise inside Agent.step: a std of 0
    or -1, a range of 1e300, odometry of 1e300 m, a start that is not a pose; and an
    Outgoing naming one map twice for a contact (its expansion would grow a small message
    into a huge StepInput) or one contact twice. Each is refused naming the field."""
    si = StepInput(
        v=SCHEMA_VERSION, robot=0, step=1,
        odometry=Odometry(dx=0.1, dy=0.0, dtheta=0.0, sigma_xy=0.01, sigma_theta=0.002),
        measurements=Array.of(np.array([[0.1, 2.0]])), sigma_bearing=0.02, sigma_range=0.05,
        contacts=[], delivered=[])
    assert decode(encode(si), StepInput, robot=0) == si
    odo = si.odometry
    for change, field in (
        ({"sigma_range": 0.0}, "StepInput.sigma_range"),
        ({"sigma_bearing": -1.0}, "StepInput.sigma_bearing"),
        ({"measurements": Array.of(np.array([[0.1, 1e300]]))}, "StepInput.measurements"),
        ({"odometry": msgspec.structs.replace(odo, dx=1e300)}, "StepInput.odometry"),
        ({"odometry": msgspec.structs.replace(odo, sigma_theta=0.0)},
         "StepInput.odometry.sigma_theta"),
        ({"odometry": msgspec.structs.replace(odo, sigma_y=-0.1)}, "StepInput.odometry.sigma_y"),
        ({"start": [1.0, 2.0]}, "StepInput.start"),
    ):
        with pytest.raises(MessageError, match=field.replace(".", r"\.")):
            decode(encode(msgspec.structs.replace(si, **change)), StepInput, robot=0)
    out = _outgoing()
    twice = msgspec.structs.replace(out, messages=[MapRef(to=2, maps=[0, 0])])
    with pytest.raises(MessageError, match="a map index repeats"):
        decode(encode(twice), Outgoing, robot=1)
    same_to = msgspec.structs.replace(out, messages=[MapRef(to=2, maps=[0]),
                                                     MapRef(to=2, maps=[1])])
    with pytest.raises(MessageError, match="one message per contact"):
        decode(encode(same_to), Outgoing, robot=1)
