"""Every message schema of ddfsim and the one codec (MessagePack via msgspec).

Schemas are msgspec Structs, decoded against their type, so a decode validates types and
rejects unknown fields. On top of that :func:`decode` checks the schema version, array
shapes and dtypes, finiteness, the sender against the robot id of the key, and the size cap.
Any failure raises :class:`MessageError` with a one-line reason naming the field; callers
drop the message, count it in ``messages_rejected`` and go on.

Numpy arrays travel as :class:`Array` (raw little-endian bytes, dtype, shape), checked
before ``np.frombuffer``. Never pickle.

Frames and units: a robot's *own frame* is the frame of its first pose (its start); poses
are ``[x m, y m, theta rad]``; bearings are radians counter-clockwise from the robot's
heading, ranges metres.

Pure module.
"""

from __future__ import annotations

import functools
import hashlib
import math
from collections.abc import Sequence
from typing import Any, TypeVar

import msgspec
import numpy as np

# The wire schema's version, in every message's ``v``: decode refuses any other, so two
# processes built from different schemas fail loudly instead of misreading each other.
# Raised whenever a message's fields or their meaning change.
SCHEMA_VERSION = 6

MAX_FRAME = 65535
"""The largest sensor frame index a StepInput may carry (``StepInput.frames``)."""

MAX_LANDMARK_ID = 2**32 - 1
"""The largest local landmark id a map or report may name (gtsam keys hold 56 bits; the
world's scorer keeps a label per id)."""

MAX_SIGMA = 1e6
"""m or rad; the largest noise std a message may state (every std must be > 0)."""

MAX_MAGNITUDE = 1e6
"""m or rad; the largest |value| of a measurement, odometry or start component: a real
sensor's readings are far below it, and beyond it float64 geometry loses its metres."""


def _check_sigma(value: float, path: str) -> None:
    if not 0.0 < value <= MAX_SIGMA:
        raise MessageError(f"{path}: a std must be in (0, {MAX_SIGMA:g}], got {value!r}")


def _check_magnitude(values: Any, path: str) -> None:
    a = np.asarray(values, float)
    if a.size and float(np.abs(a).max()) > MAX_MAGNITUDE:
        raise MessageError(f"{path}: |value| over {MAX_MAGNITUDE:g}")

_DTYPES = {k: np.dtype(k) for k in ("<f8", "<f4", "<i8", "<i4")}


class MessageError(ValueError):
    """A message that fails decoding or validation; the text names the field."""


class Array(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """A numpy array on the wire: little-endian dtype string, shape, raw bytes."""

    dtype: str
    shape: tuple[int, ...]
    data: bytes

    @staticmethod
    def of(a: Any, dtype: str = "<f8") -> Array:
        arr = np.ascontiguousarray(np.asarray(a, dtype=np.dtype(dtype)))
        return Array(dtype=dtype, shape=tuple(int(s) for s in arr.shape), data=arr.tobytes())

    def numpy(self, field: str = "array", check: bool = True) -> np.ndarray:
        """The array, after checking dtype, shape against byte length, and finiteness.

        ``check=False`` skips the finiteness scan, for arrays :func:`decode` already
        validated (the layout checks always run: they guard ``np.frombuffer``).
        """
        dt = _DTYPES.get(self.dtype)
        if dt is None:
            raise MessageError(f"{field}: unsupported dtype {self.dtype!r}")
        if len(self.shape) > 4 or any(not 0 <= s < 2**31 for s in self.shape):
            raise MessageError(f"{field}: bad shape {self.shape}")
        itemsize = dt.itemsize
        if math.prod(self.shape) * itemsize != len(self.data):
            raise MessageError(
                f"{field}: shape {self.shape} x {itemsize} B != {len(self.data)} B of data"
            )
        try:
            arr = np.frombuffer(self.data, dtype=dt).reshape(self.shape)
        except (ValueError, OverflowError) as exc:  # e.g. a zero dimension beside a huge one
            raise MessageError(f"{field}: shape {self.shape}: {exc}") from None
        if check and dt.kind == "f" and not np.isfinite(arr).all():
            raise MessageError(f"{field}: non-finite values")
        return arr


class Odometry(msgspec.Struct, frozen=True, forbid_unknown_fields=True, omit_defaults=True):
    """Relative motion from the previous pose, in the previous pose's body frame, and the
    standard deviations of its independent noise per axis (:meth:`sigmas`)."""

    dx: float  # m, forward
    dy: float  # m, left
    dtheta: float  # rad
    sigma_xy: float  # m, std of dx, and of dy unless sigma_y is given
    sigma_theta: float  # rad
    sigma_y: float | None = None  # m, std of dy (None: sigma_xy)

    def sigmas(self) -> tuple[float, float, float]:
        """``(sigma_x m, sigma_y m, sigma_theta rad)``: the noise std of dx, dy, dtheta."""
        sy = self.sigma_xy if self.sigma_y is None else self.sigma_y
        return float(self.sigma_xy), float(sy), float(self.sigma_theta)


class CondensedMap(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """A robot's local map with every pose marginalized: a Gaussian on its landmarks.

    In the robot's own frame. ``landmark_ids``: (n,) int64 local ids; ``lin_point``:
    (n, 2) m, the linearization point; ``information_upper``: the upper triangle (row
    major, diagonal included) of the 2n x 2n information matrix over
    ``[l0.x, l0.y, l1.x, ...]``; ``information_vector``: (2n,) at the linearization point
    (the Gaussian is ``exp(-1/2 d' H d + eta' d)`` in the deviation ``d`` from it).
    """

    robot: int
    version: int  # the step it was made
    landmark_ids: Array
    lin_point: Array
    information_upper: Array
    information_vector: Array


class MapMessage(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """Robot-to-robot payload: condensed maps (own and relayed) for one contact.

    ``started_over``: the step at which the sender started over with nothing (it rejoined
    without a checkpoint; None: never). Its contacts then send it their whole caches again,
    its own last map before that step among them (robot_agent/cache.py).
    """

    sender: int
    to: int
    step: int
    maps: list[CondensedMap]
    started_over: int | None = None


class StepInput(msgspec.Struct, frozen=True, forbid_unknown_fields=True, tag="step_input"):
    """World -> agent for step k: what the robot sensed and what reached it.

    ``measurements``: (m, 2) float64 ``[bearing rad, range m]`` in the robot's body frame
    at step k. ``landmark_ids``: (m,) int64 truth ids, present only in the
    ``association: known`` oracle mode. ``odometry`` is None at step 0. ``start`` is the
    true start pose ``[x, y, theta]`` only when ``agent.known_start`` is on (on a resume
    input: the true pose at this step, where an agent that starts over begins). ``frames``:
    (m,) int64 sensor frame of each measurement within the step, in time order (0, 1, ...;
    None = one frame): a frame reports each landmark at most once, two frames of one step
    may report the same landmark (a camera faster than the step, as in MRCLAM).
    ``resume_from``: set on the first input of a robot the world re-admits after it died
    (robot_agent/checkpoint.py): the last step it completed before, from whose pose
    ``odometry`` runs (the motion of the steps it missed, composed); None: from step - 1.
    """

    v: int
    robot: int
    step: int
    odometry: Odometry | None
    measurements: Array
    sigma_bearing: float
    sigma_range: float
    contacts: list[int]
    delivered: list[MapMessage]
    landmark_ids: Array | None = None
    start: list[float] | None = None
    frames: Array | None = None
    resume_from: int | None = None


class MapRef(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """One contact's message within an :class:`Outgoing`: ``maps`` are indices into
    ``Outgoing.maps``."""

    to: int
    maps: list[int]


class Outgoing(msgspec.Struct, frozen=True, forbid_unknown_fields=True, tag="outgoing"):
    """Agent -> world: the messages a robot sends at step k, one per contact.

    Each distinct condensed map travels once, in ``maps``; ``messages`` name theirs by
    index. A robot's new map goes to every contact, so at paper scale a step's messages
    held each map about 1.8 times. The world delivers them as the :class:`MapMessage` s of
    :meth:`map_messages` (sender ``robot``, step ``step``, ``started_over``), and counts
    each one's bytes as sent alone: the radio sends one message per contact.
    """

    v: int
    robot: int
    step: int
    maps: list[CondensedMap]
    messages: list[MapRef]
    started_over: int | None = None

    @classmethod
    def of(cls, robot: int, step: int, per_contact: list[tuple[int, list[CondensedMap]]],
           started_over: int | None = None) -> Outgoing:
        """The Outgoing of ``(contact, its maps)`` pairs, each map (by robot and version)
        once."""
        index: dict[tuple[int, int], int] = {}
        maps: list[CondensedMap] = []
        refs = []
        for to, cms in per_contact:
            idx = []
            for cm in cms:
                k = (cm.robot, cm.version)
                if k not in index:
                    index[k] = len(maps)
                    maps.append(cm)
                idx.append(index[k])
            refs.append(MapRef(to=int(to), maps=idx))
        return cls(v=SCHEMA_VERSION, robot=int(robot), step=int(step), maps=maps,
                   messages=refs, started_over=started_over)

    def map_messages(self) -> list[MapMessage]:
        """The messages as their contacts receive them (indices checked by decode)."""
        return [MapMessage(sender=self.robot, to=ref.to, step=self.step,
                           maps=[self.maps[i] for i in ref.maps],
                           started_over=self.started_over) for ref in self.messages]


class Metrics(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """Per-step metrics an agent reports (times are wall seconds: measurement only)."""

    local_landmarks: int = 0
    neighborhood_robots: int = 0
    neighborhood_landmarks: int = 0
    correspondences: int = 0
    neighborhood_iterations: int = 0
    neighborhood_time_s: float = 0.0
    local_time_s: float = 0.0
    condense_time_s: float = 0.0
    bytes_in: int = 0
    messages_in: int = 0
    cache_size: int = 0
    # Messages this robot's agent process dropped so far (malformed, oversized, wrong
    # version, spoofed, stale or duplicate inputs), cumulative; the world sums the last
    # reported values into summary.json so agent-side rejections are visible in one place.
    rejected: int = 0
    # Own map matches association.cycle_check dropped so far (the weakest of a cycle of
    # three matches whose composed frame contradicts a direct search), cumulative.
    cycle_drops: int = 0


class NeighborhoodLandmark(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """One landmark of the neighborhood map, in the reporting robot's own frame.

    ``members``: the ``[robot, local id]`` pairs fused into it (correspondences).
    ``xy`` m, ``cov`` the 2x2 covariance (row major, m^2).
    """

    members: list[tuple[int, int]]
    xy: tuple[float, float]
    cov: tuple[float, float, float, float]


class NeighborhoodMap(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """The neighborhood map of a report, in the reporting robot's own frame, by column.

    ``xy`` (n, 2) float64 m and ``cov`` (n, 4) float64 m^2 (each landmark's 2x2 covariance,
    row major); ``members`` (M, 3) int64 rows ``[landmark row, robot, local id]``, the
    correspondences fused into each landmark, rows ascending by landmark. Why columns: the
    world decodes every robot's report every step, and a struct per landmark
    (:class:`NeighborhoodLandmark`) costs a Python object each to decode, where arrays
    decode at memcpy speed; the scorer works on arrays anyway (docs/decisions.md, "The
    neighborhood report by column").
    """

    xy: Array
    cov: Array
    members: Array

    @staticmethod
    def of_arrays(xy: Any, cov: Any, members: Any) -> NeighborhoodMap:
        """From numpy: ``xy`` (n, 2), ``cov`` (n, 4) or (n, 2, 2), ``members`` (M, 3)."""
        n = int(np.shape(xy)[0])
        return NeighborhoodMap(
            xy=Array.of(np.reshape(xy, (n, 2))),
            cov=Array.of(np.reshape(cov, (n, 4))),
            members=Array.of(np.reshape(members, (-1, 3)), "<i8"),
        )

    @staticmethod
    def of(landmarks: Sequence[NeighborhoodLandmark]) -> NeighborhoodMap:
        """From one :class:`NeighborhoodLandmark` per landmark (tests, small maps)."""
        rows = [(k, int(r), int(i)) for k, nl in enumerate(landmarks) for r, i in nl.members]
        return NeighborhoodMap.of_arrays(
            np.array([nl.xy for nl in landmarks], float).reshape(-1, 2),
            np.array([nl.cov for nl in landmarks], float).reshape(-1, 4),
            np.array(rows, np.int64).reshape(-1, 3),
        )

    def __len__(self) -> int:
        return int(self.xy.shape[0])

    def member_lists(self) -> list[list[tuple[int, int]]]:
        """Per landmark, its ``(robot, local id)`` members."""
        out: list[list[tuple[int, int]]] = [[] for _ in range(len(self))]
        for k, r, i in self.members.numpy(check=False).tolist():
            out[k].append((r, i))
        return out

    def landmarks(self) -> list[NeighborhoodLandmark]:
        """One :class:`NeighborhoodLandmark` per landmark (the viewer's detail, the final
        estimates file, tests)."""
        xy, cov = self.xy.numpy(check=False).tolist(), self.cov.numpy(check=False).tolist()
        return [
            NeighborhoodLandmark(members=ms, xy=tuple(p), cov=tuple(c))  # type: ignore[arg-type]
            for ms, p, c in zip(self.member_lists(), xy, cov, strict=True)
        ]


EMPTY_NEIGHBORHOOD = NeighborhoodMap.of_arrays(np.zeros((0, 2)), np.zeros((0, 4)),
                                               np.zeros((0, 3), np.int64))


class StepReport(msgspec.Struct, frozen=True, forbid_unknown_fields=True, tag="report"):
    """Agent -> world after step k (the barrier).

    ``associations``: (m,) int64, the local landmark id each of this step's measurements
    was given (-1 = discarded). ``local_ids`` (n,) / ``local_xy`` (n, 2): the local map in
    the robot's own frame. ``neighborhood``: the neighborhood map at its last refresh.
    ``transforms``: for each other robot j in the neighborhood, ``[j, x, y, theta]``, the
    pose of j's frame in this robot's frame. ``relabels``: (r, 3) int64 rows ``[step,
    measurement index, new local id]``, measurements of this or earlier steps whose local
    id changed at this step (``agent.reassociate_every``; -1: now discarded; a discarded
    measurement may be given an id again, ``agent.reassociate_discarded``), or None.
    ``frame_step``: the step whose pose is the origin of the robot's own frame (0; a robot
    that started over without a checkpoint: the step it started over at, until it took its
    old map back and mapped on in that map's frame).
    """

    v: int
    robot: int
    step: int
    metrics: Metrics
    associations: Array
    local_ids: Array
    local_xy: Array
    neighborhood: NeighborhoodMap
    transforms: list[tuple[int, float, float, float]] = []
    pose: tuple[float, float, float] | None = None
    relabels: Array | None = None
    frame_step: int = 0


class Control(msgspec.Struct, frozen=True, forbid_unknown_fields=True, tag="control"):
    """World -> all: ``start`` (with the config as YAML text), ``stop``, or ``forget``:
    the agents of ``robots`` lose their state (the emulated kill of a run whose restarts
    come back without a checkpoint, ``faults.restart_from: neighbours``)."""

    v: int
    command: str
    run: str
    config_yaml: str = ""
    robots: list[int] = []


Message = StepInput | Outgoing | StepReport | Control
T = TypeVar("T", StepInput, Outgoing, StepReport, Control)

_encoder = msgspec.msgpack.Encoder()
_decoders: dict[type, msgspec.msgpack.Decoder] = {}


def encode(msg: msgspec.Struct) -> bytes:
    """The one encoder: MessagePack bytes of a schema Struct."""
    return _encoder.encode(msg)


# Values that need no check (msgspec has checked their types); only floats can be
# non-finite.
_LEAVES = frozenset({int, bool, str, bytes, type(None)})
_NUMBERS = frozenset({int, bool, float})


def _check_arrays(obj: Any, path: str) -> None:
    """Walk a decoded message and validate every Array and float on the way.

    Dispatch is on the exact type, and leaves are skipped before a path is formatted:
    a message holds dozens of integers (ids, steps, contacts), and every message is walked
    twice (by the world and by an agent), so this walk is on every step's path."""
    t = type(obj)
    if t in _LEAVES:
        return
    if t is float:
        if not math.isfinite(obj):
            raise MessageError(f"{path}: non-finite value")
        return
    if t is Array:
        obj.numpy(path)
        return
    if t is CondensedMap:
        return  # every map is checked whole by _check_condensed (arrays once, not twice)
    if isinstance(obj, (list, tuple)):
        if not obj:
            return
        t0 = type(obj[0])
        if t0 in _NUMBERS and all(type(x) in _NUMBERS for x in obj) and all(
                math.isfinite(x) for x in obj if type(x) is float):
            return  # numbers, all finite (else the walk below names the bad one)
        for i, item in enumerate(obj):
            _check_arrays(item, f"{path}[{i}]")
        return
    if isinstance(obj, msgspec.Struct):
        for name in obj.__struct_fields__:
            value = getattr(obj, name)
            if type(value) not in _LEAVES:
                _check_arrays(value, f"{path}.{name}" if path else name)


def _check_condensed(cm: CondensedMap, path: str) -> None:
    ids = cm.landmark_ids.numpy(f"{path}.landmark_ids")
    n = ids.shape[0] if ids.ndim == 1 else -1
    if ids.ndim != 1 or ids.dtype.kind != "i":
        raise MessageError(f"{path}.landmark_ids: expected (n,) integers")
    if len(set(ids.tolist())) != n:
        raise MessageError(f"{path}.landmark_ids: duplicate ids")
    if cm.lin_point.numpy(f"{path}.lin_point").shape != (n, 2):
        raise MessageError(f"{path}.lin_point: expected shape ({n}, 2)")
    m = 2 * n
    if cm.information_upper.numpy(f"{path}.information_upper").shape != (m * (m + 1) // 2,):
        raise MessageError(f"{path}.information_upper: expected {m * (m + 1) // 2} values")
    if cm.information_vector.numpy(f"{path}.information_vector").shape != (m,):
        raise MessageError(f"{path}.information_vector: expected shape ({m},)")


def _check_map_message(mm: MapMessage, path: str, sender: int | None) -> None:
    if sender is not None and mm.sender != sender:
        raise MessageError(f"{path}.sender: {mm.sender} does not match key robot {sender}")
    if mm.started_over is not None and not 0 <= mm.started_over <= mm.step:
        raise MessageError(f"{path}.started_over: {mm.started_over} not in 0..step {mm.step}")
    for i, cm in enumerate(mm.maps):
        _check_condensed(cm, f"{path}.maps[{i}]")


def payload_digest(payload: bytes) -> bytes:
    """16 bytes that tell an identical copy of a message (an input or answer sent again
    after a router outage) from any other message."""
    return hashlib.blake2b(payload, digest_size=16).digest()


def decode(
    data: bytes,
    kind: type[T],
    *,
    robot: int | None = None,
    max_bytes: int | None = None,
) -> T:
    """Decode and validate one message of schema ``kind``.

    ``robot``: the robot id the key names; the message's robot (and every map message's
    sender) must equal it. ``max_bytes``: the size cap. Raises MessageError, and nothing
    else, whatever the bytes: any other exception a decoder or check raises on hostile input
    (e.g. UnicodeDecodeError for a string that is not UTF-8) becomes one, so a receiver that
    drops and counts MessageError never dies of a message.
    """
    if max_bytes is not None and len(data) > max_bytes:
        raise MessageError(f"size: {len(data)} B over the cap of {max_bytes} B")
    try:
        return _decode(data, kind, robot)
    except MessageError:
        raise
    except Exception as exc:  # hostile bytes: whatever failed, the message is refused
        raise MessageError(f"{kind.__name__}: undecodable ({type(exc).__name__}: "
                           f"{str(exc)[:120]})") from None


def _decode(data: bytes, kind: type[T], robot: int | None) -> T:
    """:func:`decode` past the size cap; may raise other exceptions on hostile bytes."""
    dec = _decoders.get(kind)
    if dec is None:
        dec = _decoders[kind] = msgspec.msgpack.Decoder(kind)
    try:
        msg = dec.decode(data)
    except msgspec.ValidationError as exc:
        raise MessageError(f"{kind.__name__}: {exc}") from None
    except msgspec.DecodeError as exc:
        raise MessageError(f"{kind.__name__}: malformed MessagePack: {exc}") from None
    if msg.v != SCHEMA_VERSION:
        raise MessageError(f"{kind.__name__}.v: version {msg.v}, expected {SCHEMA_VERSION}")
    if robot is not None and hasattr(msg, "robot") and msg.robot != robot:
        raise MessageError(f"{kind.__name__}.robot: {msg.robot} does not match key robot {robot}")
    _check_arrays(msg, kind.__name__)
    if isinstance(msg, Outgoing):
        for i, cm in enumerate(msg.maps):
            _check_condensed(cm, f"Outgoing.maps[{i}]")
        if msg.started_over is not None and not 0 <= msg.started_over <= msg.step:
            raise MessageError(f"Outgoing.started_over: {msg.started_over} not in 0..step "
                               f"{msg.step}")
        n = len(msg.maps)
        if len({ref.to for ref in msg.messages}) != len(msg.messages):
            raise MessageError("Outgoing.messages: one message per contact (a 'to' repeats)")
        for i, ref in enumerate(msg.messages):
            bad = [j for j in ref.maps if not 0 <= j < n]
            if bad:
                raise MessageError(f"Outgoing.messages[{i}].maps: index {bad[0]} not among "
                                   f"the {n} maps")
            if len(set(ref.maps)) != len(ref.maps):
                # A map named twice would be delivered (and expanded) twice: the copies
                # would let one small message grow into a huge StepInput.
                raise MessageError(f"Outgoing.messages[{i}].maps: a map index repeats")
    elif isinstance(msg, StepInput):
        if msg.measurements.numpy().shape[1:] != (2,) or msg.measurements.numpy().ndim != 2:
            raise MessageError("StepInput.measurements: expected shape (m, 2)")
        _check_magnitude(msg.measurements.numpy(check=False), "StepInput.measurements")
        _check_sigma(msg.sigma_bearing, "StepInput.sigma_bearing")
        _check_sigma(msg.sigma_range, "StepInput.sigma_range")
        o = msg.odometry
        if msg.resume_from is not None and not (
                0 <= msg.resume_from < msg.step - 1 and o is not None):
            raise MessageError(f"StepInput.resume_from: {msg.resume_from} must be in "
                               f"0..step - 2 ({msg.step - 2}), with odometry")
        if o is not None:
            _check_magnitude([o.dx, o.dy, o.dtheta], "StepInput.odometry")
            for name, v in (("sigma_xy", o.sigma_xy), ("sigma_theta", o.sigma_theta),
                            ("sigma_y", o.sigma_y)):
                if v is not None:
                    _check_sigma(v, f"StepInput.odometry.{name}")
        if msg.start is not None:
            if len(msg.start) != 3:
                raise MessageError("StepInput.start: expected [x, y, theta]")
            _check_magnitude(msg.start, "StepInput.start")
        if msg.landmark_ids is not None:
            if msg.landmark_ids.numpy().shape != (msg.measurements.shape[0],):
                raise MessageError("StepInput.landmark_ids: one id per measurement expected")
        if msg.frames is not None:
            fr = msg.frames.numpy(check=False)
            m = msg.measurements.shape[0]
            if fr.shape != (m,) or fr.dtype.kind != "i":
                raise MessageError("StepInput.frames: one integer per measurement expected")
            if m and (int(fr.min()) < 0 or int(fr.max()) > MAX_FRAME):
                raise MessageError(f"StepInput.frames: frame indices must be in 0..{MAX_FRAME}")
        for i, mm in enumerate(msg.delivered):
            _check_map_message(mm, f"StepInput.delivered[{i}]", None)
    elif isinstance(msg, StepReport):
        # Shapes the world's scoring relies on: a report that disagrees is dropped here
        # rather than crashing the world later.
        ids = msg.local_ids.numpy(check=False)
        if ids.ndim != 1 or ids.dtype.kind != "i":
            raise MessageError("StepReport.local_ids: expected (n,) integers")
        if ids.size and (int(ids.min()) < 0 or int(ids.max()) > MAX_LANDMARK_ID):
            raise MessageError(f"StepReport.local_ids: ids must be in 0..{MAX_LANDMARK_ID}")
        if not 0 <= msg.frame_step <= msg.step:
            raise MessageError(f"StepReport.frame_step: {msg.frame_step} not in 0..step "
                               f"{msg.step}")
        if msg.local_xy.numpy(check=False).shape != (ids.shape[0], 2):
            raise MessageError(f"StepReport.local_xy: expected shape ({ids.shape[0]}, 2)")
        assoc = msg.associations.numpy(check=False)
        if assoc.ndim != 1 or assoc.dtype.kind != "i":
            raise MessageError("StepReport.associations: expected (m,) integers")
        if assoc.size and (int(assoc.min()) < -1 or int(assoc.max()) > MAX_LANDMARK_ID):
            raise MessageError(f"StepReport.associations: ids must be in -1..{MAX_LANDMARK_ID}")
        # (check=False: _check_arrays above scanned every array for non-finite values.)
        nb = msg.neighborhood
        nxy = nb.xy.numpy(check=False)
        n = nxy.shape[0] if nxy.ndim == 2 else -1
        if nxy.shape != (n, 2):
            raise MessageError("StepReport.neighborhood.xy: expected shape (n, 2)")
        if nb.cov.numpy(check=False).shape != (n, 4):
            raise MessageError(f"StepReport.neighborhood.cov: expected shape ({n}, 4)")
        mem = nb.members.numpy(check=False)
        if mem.ndim != 2 or mem.shape[1] != 3 or mem.dtype.kind != "i":
            raise MessageError("StepReport.neighborhood.members: expected (M, 3) integers")
        if mem.size and (int(mem[:, 0].min()) < 0 or int(mem[:, 0].max()) >= n
                         or bool(np.any(np.diff(mem[:, 0]) < 0))):
            raise MessageError("StepReport.neighborhood.members: landmark rows must be "
                               f"ascending in 0..{n - 1}")
        if msg.relabels is not None:
            rl = msg.relabels.numpy(check=False)
            if rl.ndim != 2 or rl.shape[1] != 3 or rl.dtype.kind != "i":
                raise MessageError("StepReport.relabels: expected (r, 3) integers")
            if rl.size and (int(rl[:, 0].max()) > msg.step or int(rl[:, 0].min()) < 0
                            or int(rl[:, 1].min()) < 0 or int(rl[:, 2].min()) < -1
                            or int(rl[:, 2].max()) > MAX_LANDMARK_ID):
                raise MessageError("StepReport.relabels: a row [step, index, id] out of range "
                                   f"(steps 0..{msg.step}, index >= 0, id >= -1)")
    return msg


# --- condensed-map helpers (pure numpy) ------------------------------------------------


@functools.lru_cache(maxsize=256)
def _triu(m: int) -> tuple[np.ndarray, np.ndarray]:
    # np.triu_indices builds two m x m masks per call, and every map packed or unpacked
    # needs them: cached per size.
    iu = np.triu_indices(m)
    for a in iu:
        a.setflags(write=False)
    return iu


def pack_upper(h: np.ndarray) -> np.ndarray:
    """Upper triangle (row major, diagonal included) of a symmetric matrix."""
    return h[_triu(h.shape[0])]


@functools.lru_cache(maxsize=256)
def _triu_flat(m: int) -> np.ndarray:
    """Flat (row-major) positions of :func:`_triu`'s entries in an m x m matrix."""
    rows, cols = _triu(m)
    flat = rows * m + cols
    flat.setflags(write=False)
    return flat


def mirror_triangle(t: np.ndarray) -> np.ndarray:
    """The symmetric matrix of square ``t``, which holds one triangle (diagonal included)
    and zeros in the other: ``t + t'`` with the diagonal halved (exact: doubling, then
    halving)."""
    full = t + t.T
    full.flat[:: t.shape[0] + 1] *= 0.5
    return full


def unpack_upper(u: np.ndarray, m: int) -> np.ndarray:
    """The symmetric m x m matrix from :func:`pack_upper`'s output.

    One scatter into the upper triangle (row-major, contiguous writes), then
    :func:`mirror_triangle`; a scatter into the transposed view would write across rows
    (docs/decisions.md, "A received map's information unpacked by one scatter")."""
    h = np.zeros(m * m)
    h[_triu_flat(m)] = u
    return mirror_triangle(h.reshape(m, m))
