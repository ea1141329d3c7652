"""Typed messages between the sensors, the front end, the back end and the user.

Every message is a frozen-by-convention ``msgspec.Struct`` tagged with its type name, so one
:func:`decode` call turns bytes (msgpack) into exactly one fully validated message or raises
:class:`MessageError`. Validation happens in ``__post_init__``, which msgspec runs on decode too:
fixed array lengths, finite numbers, symmetric covariances, image buffers of the stated size.
Nothing half-decoded ever reaches the caller.

Frames and units (``shared/MODEL.md``): times in seconds (float, sensor clock);
body B is FRD; positions in metres; node frames N are gravity-aligned; quaternions Hamilton
``xyzw``. Covariance matrices are flattened row-major; :meth:`matrix` gives them back as arrays.
Edge and loop-closure covariances are 4x4 over ``[x, y, z, yaw]``.

Sessions (``shared/MODEL.md``, "Flights as sessions"): the front end draws a random ``session`` id
at start and puts it into every ``Edge`` and ``Keyframe``; their node ids are the flight's own
(node 0 = where the filter started). Old messages without the field decode with ``session = 0``.
What the back end sends back (``Ack``, ``Reject``, ``Goal``) carries the front end's ``session``,
the back end's own random ``backend`` id (announced in its liveliness token) and the ``digest``
of the message it answers; with a shared secret also an HMAC (``mac``, see ``shared/transport.py``).

Decoding checks the form of a message (lengths, finite numbers, symmetric covariances); whether its
content is sane (positive definite covariances, node ids that follow the graph) is the back end's
check (``backend/validation.py``), so that a journal written by an older version still decodes.
"""

from __future__ import annotations

import hashlib
import math
from typing import Annotated, Literal, Union

import msgspec
import numpy as np

__all__ = [
    "MessageError", "ImuSample", "SonarSample", "RgbdFrame", "FilterState", "Edge", "Keyframe",
    "LoopClosure", "Goal", "Ack", "Reject", "MapUpdate", "NodeGuess", "CameraInfo", "BodyRateCommand",
    "GoalReached", "VehicleStatus", "Message", "encode", "decode", "decode_as", "digest", "SessionId",
]

F3 = Annotated[list[float], msgspec.Meta(min_length=3, max_length=3)]
F2 = Annotated[list[float], msgspec.Meta(min_length=2, max_length=2)]
F4 = Annotated[list[float], msgspec.Meta(min_length=4, max_length=4)]
F16 = Annotated[list[float], msgspec.Meta(min_length=16, max_length=16)]
NodeId = Annotated[int, msgspec.Meta(ge=0)]
#: A random id (front-end flight or back-end run), 0 = none / older sender; fits a signed 64-bit int.
SessionId = Annotated[int, msgspec.Meta(ge=0, le=(1 << 63) - 1)]


class MessageError(ValueError):
    """Bytes that are not a valid relnav message (the reason is in the text). ``kind`` classifies it
    for counting and logging once: ``"malformed"`` (not msgpack / not a message), ``"invalid"`` (a
    message that fails its checks) or ``"unexpected"`` (a valid message of the wrong type)."""

    def __init__(self, text: str, kind: str = "invalid"):
        super().__init__(text)
        self.kind = kind


def _finite(name: str, values) -> None:
    if isinstance(values, (int, float)):
        values = (values,)
    for v in values:
        if not math.isfinite(v):
            raise ValueError(f"{name} must be finite, got {v!r}")


def _check_cov(name: str, flat: list[float], n: int) -> None:
    _finite(name, flat)
    C = np.asarray(flat).reshape(n, n)
    if not np.allclose(C, C.T, rtol=1e-6, atol=1e-12 * max(1.0, float(np.abs(C).max()))):
        raise ValueError(f"{name} must be symmetric")
    if np.any(np.diag(C) < 0):
        raise ValueError(f"{name} has a negative variance")


class _Msg(msgspec.Struct, tag=True, forbid_unknown_fields=True, kw_only=True):
    pass


class ImuSample(_Msg):
    """Gyro (rad/s) and accelerometer specific force (m/s^2), both in B (FRD)."""

    t: float
    gyro: F3
    accel: F3

    def __post_init__(self) -> None:
        _finite("t", self.t)
        # NaN / inf samples are representable on purpose (drivers emit them); the filter rejects
        # them with a counted warning. Only the timestamp must be a number.


class SonarSample(_Msg):
    """Range (m) along body +z to the floor. Drivers' out-of-range readings are not sent."""

    t: float
    range: float

    def __post_init__(self) -> None:
        _finite("t", self.t)


class RgbdFrame(_Msg):
    """A colour image (rgb8, H x W x 3) and a registered z-depth image (uint16 millimetres, 0 = hole)."""

    t: float
    width: Annotated[int, msgspec.Meta(ge=1)]
    height: Annotated[int, msgspec.Meta(ge=1)]
    color: bytes
    depth: bytes
    seq: int = 0

    def __post_init__(self) -> None:
        _finite("t", self.t)
        if len(self.color) != self.width * self.height * 3:
            raise ValueError(
                f"color has {len(self.color)} bytes, expected {self.width}x{self.height}x3"
            )
        if len(self.depth) != self.width * self.height * 2:
            raise ValueError(
                f"depth has {len(self.depth)} bytes, expected {self.width}x{self.height}x2"
            )

    @classmethod
    def from_arrays(cls, t: float, color: np.ndarray, depth_m: np.ndarray, seq: int = 0) -> "RgbdFrame":
        h, w = depth_m.shape
        d = np.where(np.isfinite(depth_m) & (depth_m > 0), np.round(depth_m * 1000.0), 0)
        d = np.clip(d, 0, 65535).astype("<u2")
        return cls(t=float(t), width=w, height=h, color=np.ascontiguousarray(color, dtype=np.uint8).tobytes(),
                   depth=d.tobytes(), seq=seq)

    def color_array(self) -> np.ndarray:
        return np.frombuffer(self.color, dtype=np.uint8).reshape(self.height, self.width, 3)

    def depth_mm(self) -> np.ndarray:
        return np.frombuffer(self.depth, dtype="<u2").reshape(self.height, self.width)

    def depth_m(self) -> np.ndarray:
        """Depth in metres as float32, NaN where the sensor gave no return."""
        d = self.depth_mm().astype(np.float32) * 1e-3
        d[d == 0] = np.nan
        return d


class FilterState(_Msg):
    """The relative MEKF's state at time ``t`` with its error-state covariance (order of shared/MODEL.md)."""

    t: float
    node: NodeId
    p_NB: F3
    q_NB_xyzw: F4
    v_B: F3
    b_g: F3
    b_a: F2
    P: list[float]  # n x n row-major, n = 14 or 20
    q_BC_xyzw: F4 | None = None
    p_BC: F3 | None = None

    def __post_init__(self) -> None:
        _finite("t", self.t)
        for name in ("p_NB", "q_NB_xyzw", "v_B", "b_g", "b_a"):
            _finite(name, getattr(self, name))
        n = int(round(math.sqrt(len(self.P))))
        if n * n != len(self.P) or n not in (14, 20):
            raise ValueError(f"P must be 14x14 or 20x20, got {len(self.P)} numbers")
        _check_cov("P", self.P, n)

    def matrix(self) -> np.ndarray:
        n = int(round(math.sqrt(len(self.P))))
        return np.asarray(self.P).reshape(n, n)


class Edge(_Msg):
    """Relative pose of node ``to_node`` in node ``from_node``'s frame: 4-DoF, ``[x, y, z, yaw]``.

    ``cross_covariance`` (optional, 16 numbers row-major, or empty when unknown): ``E[e e_prev^T]``,
    the 4x4 cross-covariance of this edge's error ``e`` with the error of the previous edge
    ``from_node - 1 -> from_node`` (consecutive edges of the relative filter are correlated: the
    velocity, bias and roll/pitch errors carry over a reset)."""

    from_node: NodeId
    to_node: NodeId
    t: float  # image time of the new keyframe
    translation: F3
    yaw: float
    covariance: F16  # 4x4 over [x, y, z, yaw], row-major
    cross_covariance: list[float] = msgspec.field(default_factory=list)
    session: SessionId = 0  # the front end's flight (0: older front ends)

    def __post_init__(self) -> None:
        _finite("t", self.t)
        _finite("translation", self.translation)
        _finite("yaw", self.yaw)
        _check_cov("covariance", self.covariance, 4)
        if self.to_node == self.from_node:
            raise ValueError("an edge must join two different nodes")
        if self.cross_covariance:
            if len(self.cross_covariance) != 16:
                raise ValueError(f"cross_covariance must have 16 numbers (or none), got {len(self.cross_covariance)}")
            _finite("cross_covariance", self.cross_covariance)

    def matrix(self) -> np.ndarray:
        return np.asarray(self.covariance).reshape(4, 4)

    def cross_matrix(self) -> np.ndarray | None:
        """``E[e e_prev^T]`` (4x4), or None when the edge carries none."""
        return np.asarray(self.cross_covariance).reshape(4, 4) if self.cross_covariance else None


class Keyframe(_Msg):
    """What the back end needs of a keyframe for loop closure."""

    node: NodeId
    t: float
    roll: float
    pitch: float
    fx: float
    fy: float
    cx: float
    cy: float
    width: Annotated[int, msgspec.Meta(ge=1)]
    height: Annotated[int, msgspec.Meta(ge=1)]
    T_BC: Annotated[list[float], msgspec.Meta(min_length=16, max_length=16)]
    color: bytes = b""  # rgb8 or empty
    depth: bytes = b""  # uint16 mm or empty
    keypoints: list[float] = msgspec.field(default_factory=list)  # u, v, depth triples
    descriptors: bytes = b""  # N x 32 ORB descriptors, uint8
    session: SessionId = 0  # the front end's flight (as in Edge)

    def __post_init__(self) -> None:
        for name in ("t", "roll", "pitch", "fx", "fy", "cx", "cy"):
            _finite(name, getattr(self, name))
        _finite("T_BC", self.T_BC)
        if self.color and len(self.color) != self.width * self.height * 3:
            raise ValueError("color size does not match width x height x 3")
        if self.depth and len(self.depth) != self.width * self.height * 2:
            raise ValueError("depth size does not match width x height x 2")
        if len(self.keypoints) % 3:
            raise ValueError("keypoints must be (u, v, depth) triples")
        if self.descriptors and len(self.descriptors) != 32 * (len(self.keypoints) // 3):
            raise ValueError("descriptors must be 32 bytes per keypoint")


class LoopClosure(_Msg):
    """A measured relative pose between two nodes (same layout as :class:`Edge`)."""

    from_node: NodeId
    to_node: NodeId
    translation: F3
    yaw: float
    covariance: F16
    source: str = "place-recognition"  # or "operator", "robot:<name>", ...
    id: int = 0

    def __post_init__(self) -> None:
        _finite("translation", self.translation)
        _finite("yaw", self.yaw)
        _check_cov("covariance", self.covariance, 4)
        if self.to_node == self.from_node:
            raise ValueError("a loop closure must join two different nodes")

    def matrix(self) -> np.ndarray:
        return np.asarray(self.covariance).reshape(4, 4)


class Goal(_Msg):
    """A goal position (and yaw) in a frame: ``"node"`` (node ``node``'s frame) or ``"global"`` (W).

    From an operator, ``node`` is a node of the map (its key, as in ``MapUpdate``). From the back end
    to a front end (``backend/goal``), ``node`` is the front end's own node id in flight ``session``,
    and ``backend`` / ``mac`` authenticate the sender as for :class:`Ack`."""

    goal_id: int
    frame: Literal["node", "global"]
    position: F3
    yaw: float = 0.0
    node: NodeId = 0
    session: SessionId = 0
    backend: SessionId = 0
    mac: bytes = b""

    def __post_init__(self) -> None:
        _finite("position", self.position)
        _finite("yaw", self.yaw)


class Ack(_Msg):
    """The back end has stored (journal flushed) the message ``kind`` with the given key.

    ``session``: the flight of an edge / keyframe (0 otherwise); ``digest``: :func:`digest` of the
    message acknowledged (a sender drops only the message it holds with that digest); ``backend``:
    the acknowledging back end's random id (its liveliness token ``<prefix>/alive/backend/<id hex>``);
    ``mac``: HMAC-SHA256 over the rest with the shared secret, when one is configured."""

    kind: Literal["edge", "keyframe", "loop_closure", "goal"]
    key: int  # edge: to_node; keyframe: node; loop closure / goal: its id
    session: SessionId = 0
    digest: SessionId = 0
    backend: SessionId = 0
    mac: bytes = b""


class Reject(_Msg):
    """The back end refused the message ``kind`` / ``key`` (same fields as :class:`Ack`) and will
    never store it: ``reason`` says why (``code``: a short class of the reason, e.g.
    ``"covariance"``, ``"node_id"``, ``"conflict"``). The sender stops re-sending it."""

    kind: Literal["edge", "keyframe", "loop_closure", "goal"]
    key: int
    code: Annotated[str, msgspec.Meta(max_length=40)]
    reason: Annotated[str, msgspec.Meta(max_length=1000)]
    session: SessionId = 0
    digest: SessionId = 0
    backend: SessionId = 0
    mac: bytes = b""


class MapUpdate(_Msg):
    """The back end's current map for viewers: node poses ``[x, y, z, yaw]`` in W (4 per node,
    flattened), the edges ``(from, to)`` that are odometry and those that are accepted loop
    closures (pairs, flattened). ``version`` grows with every optimisation."""

    version: int
    nodes: list[int]
    poses: list[float]
    odometry: list[int] = msgspec.field(default_factory=list)
    loops: list[int] = msgspec.field(default_factory=list)
    parts: list[int] = msgspec.field(default_factory=list)  # per node: which disconnected part (0, 1, ...)

    def __post_init__(self) -> None:
        if len(self.poses) != 4 * len(self.nodes):
            raise ValueError(f"poses must have 4 numbers per node ({len(self.nodes)} nodes, {len(self.poses)} numbers)")
        if self.parts and len(self.parts) != len(self.nodes):
            raise ValueError(f"parts must have one number per node ({len(self.nodes)} nodes, {len(self.parts)} numbers)")
        _finite("poses", self.poses)
        if len(self.odometry) % 2 or len(self.loops) % 2:
            raise ValueError("odometry and loops are (from, to) pairs")
        known = set(self.nodes)
        if any(n not in known for n in (*self.odometry, *self.loops)):
            raise ValueError("an edge refers to a node that is not in the map")


class NodeGuess(_Msg):
    """Back-end internal (to its optimiser worker): node ``node``'s initial pose ``[x, y, z, yaw]``
    in W, and with ``anchor`` a tight prior there that fixes the gauge of a part of the map that no
    edge joins to the rest (``backend/parts.py``)."""

    node: NodeId
    pose: F4
    anchor: bool = False

    def __post_init__(self) -> None:
        _finite("pose", self.pose)


class CameraInfo(_Msg):
    """What a camera driver says about its images (published about once a second, like ROS's
    ``camera_info``): pinhole intrinsics (px) of ``width`` x ``height`` images and the mounting
    ``T_BC`` (4x4 row-major, C = OpenCV optical in B = FRD, m)."""

    t: float
    width: Annotated[int, msgspec.Meta(ge=1)]
    height: Annotated[int, msgspec.Meta(ge=1)]
    fx: float
    fy: float
    cx: float
    cy: float
    T_BC: F16
    rate_hz: float = 0.0  # frame rate (0 = unknown)

    def __post_init__(self) -> None:
        for name in ("t", "fx", "fy", "cx", "cy", "rate_hz"):
            _finite(name, getattr(self, name))
        _finite("T_BC", self.T_BC)
        if not (self.fx > 0 and self.fy > 0):
            raise ValueError("fx and fy must be positive")


class BodyRateCommand(_Msg):
    """A flight-controller set point: body rates ``omega_B`` (rad/s, FRD) and collective specific
    thrust ``thrust`` (m/s^2 along body -z; ``g`` at hover), as ``frontend.controller.Controller``
    produces. ``t``: the time (s, sensor clock) of the state estimate it was computed from;
    ``seq`` grows by one per command."""

    t: float
    omega_B: F3
    thrust: Annotated[float, msgspec.Meta(ge=0.0)]
    seq: int = 0

    def __post_init__(self) -> None:
        _finite("t", self.t)
        _finite("omega_B", self.omega_B)
        _finite("thrust", self.thrust)


class GoalReached(_Msg):
    """The vehicle has reached goal ``goal_id``: at time ``t`` (s) its estimated position
    ``position`` (m, in node ``node``'s frame) was ``distance`` m from the goal, and it was slow."""

    goal_id: int
    t: float
    node: NodeId
    position: F3
    distance: Annotated[float, msgspec.Meta(ge=0.0)]

    def __post_init__(self) -> None:
        _finite("t", self.t)
        _finite("position", self.position)
        _finite("distance", self.distance)


class VehicleStatus(_Msg):
    """What the (simulated) vehicle's flight controller reports, about twice a second: its mode
    (``waiting`` for the first command, ``offboard`` following commands, ``failsafe`` braking and
    holding height after commands stopped, ``landing``, ``landed``), the age (s) of the last
    command, and the collisions counted so far (the simulator checks them against the true room)."""

    t: float
    mode: Literal["waiting", "offboard", "failsafe", "landing", "landed"]
    command_age_s: float
    collisions: Annotated[int, msgspec.Meta(ge=0)] = 0
    commands: Annotated[int, msgspec.Meta(ge=0)] = 0

    def __post_init__(self) -> None:
        _finite("t", self.t)


Message = Union[ImuSample, SonarSample, RgbdFrame, FilterState, Edge, Keyframe, LoopClosure, Goal, Ack, Reject,
                MapUpdate, NodeGuess, CameraInfo, BodyRateCommand, GoalReached, VehicleStatus]

def _enc_hook(obj):
    # Structs built from numpy values (``list(arr)``, ``float(np.float64)`` forgotten) still encode.
    if isinstance(obj, (np.ndarray, np.generic)):
        return obj.tolist()
    raise NotImplementedError(f"cannot encode {type(obj).__name__}")


_encoder = msgspec.msgpack.Encoder(enc_hook=_enc_hook)
_decoder = msgspec.msgpack.Decoder(Message)


def encode(msg: Message) -> bytes:
    return _encoder.encode(msg)


def decode(data: bytes) -> Message:
    """Bytes -> one validated message, or :class:`MessageError` naming what is wrong."""
    try:
        return _decoder.decode(data)
    except msgspec.ValidationError as e:
        raise MessageError(f"invalid message: {e}", "invalid") from None
    except msgspec.DecodeError as e:
        raise MessageError(f"malformed message: {e}", "malformed") from None


def decode_as(data: bytes, kind: type) -> Message:
    """Like :func:`decode` but also insists on the message type."""
    msg = decode(data)
    if not isinstance(msg, kind):
        raise MessageError(f"expected {kind.__name__}, got {type(msg).__name__}", "unexpected")
    return msg


def digest(msg: Message) -> int:
    """A 63-bit fingerprint of ``msg``: what an :class:`Ack` or :class:`Reject` names, so that the
    sender drops exactly the message it was about. BLAKE2b of the canonical encoding (encoded,
    decoded, encoded again: ``position=[1, 0, 0]`` and ``[1.0, 0.0, 0.0]`` are one message, as the
    receiver sees it)."""
    data = encode(_decoder.decode(encode(msg)))
    return int.from_bytes(hashlib.blake2b(data, digest_size=8).digest(), "little") >> 1
