"""The telemetry message set, version 1: one encoder/decoder used by both ends.

Every datagram is ``header | payload | crc16`` (little-endian, no padding); the
layout of each message is written down in ``docs/telemetry.md`` and in the
``struct`` formats below (the two are checked against each other by
tests/test_telemetry_protocol.py).

Header (28 bytes, ``HEADER``)::

    magic   2s  b"TP"
    version u8  PROTOCOL_VERSION (1)
    type    u8  MsgType
    module  u8  sending module's index
    flags   u8  bit 0: simulated module; other bits 0
    length  u16 payload length [bytes]
    seq     u32 per-module sequence number over all message types (wraps at 2**32)
    t_cap   f64 capture time of the content [s] (the module's clock; simulated time in sim)
    t_send  f64 send time [s] (sender's wall clock, Unix epoch)

The CRC is CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no final
xor; check value 0x29B1 for b"123456789") over header and payload, appended
little-endian. It is the CRC the Python standard library computes in C as
``binascii.crc_hqx(data, 0xFFFF)``. Every datagram is at most ``MAX_DATAGRAM``
(1471) bytes so that it fits one Ethernet/Wi-Fi frame without IP fragmentation
(1500 MTU - 20 IP - 8 UDP = 1472 bytes of UDP payload; the project asks for less).

Why ``struct`` and not MAVLink 2: the messages are this project's own (relative pose
with covariance diagonal, per-camera AprilTag corners, PWM/valve states), so MAVLink
would need a custom dialect XML and generated code on both ends anyway (pymavlink's
generator on the station, the C generator on the Teensy); MAVLink's payloads are
capped at 255 bytes, so a camera's tag corners would have to be split; and its
24-bit sequence is 8 bits per system. A struct layout is decodable by the Teensy
with a packed C struct, versioned by one byte, and checked by a standard CRC.
Costs that MAVLink would have saved: no ecosystem tools (QGroundControl), no
signing. See docs/telemetry.md.

Floating-point state is sent as float64 so that a recording's measurements and
thrust inputs reproduce the live estimator bit for bit on replay
(tpods_vision.telemetry.replay); image corners are float32 (OpenMV's own precision).
"""

from __future__ import annotations

import binascii
import enum
import struct
from dataclasses import dataclass
from typing import ClassVar

MAGIC = b"TP"
PROTOCOL_VERSION = 1
HEADER = struct.Struct("<2sBBBBHIdd")
CRC = struct.Struct("<H")
HEADER_SIZE = HEADER.size            # 28
OVERHEAD = HEADER_SIZE + CRC.size    # 30
MAX_DATAGRAM = 1471                  # "each datagram under 1472 bytes"
MAX_PAYLOAD = MAX_DATAGRAM - OVERHEAD
FLAG_SIMULATED = 0x01


class MsgType(enum.IntEnum):
    """Message type codes (header byte 3)."""

    STATE = 1        # relative-pose estimate with covariance diagonal
    TRUTH = 2        # simulated modules only: true relative state and world poses
    DETECTIONS = 3   # one camera's AprilTag detections (corners)
    MEASUREMENT = 4  # one pose measurement as given to the EKF (replay input)
    CONTROL = 5      # controller mode and set point
    THRUST = 6       # thrust commands, EKF thrust input, mean thrusts, valve states
    LINK = 7         # the sender's link statistics
    GYRO = 8         # one gyro sample as given to the EKF (replay input)


class DecodeError(ValueError):
    """A datagram that is not a valid message; ``reason`` is one word (see REASONS)."""

    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


#: Every reason a datagram is refused, in the order the checks run.
REASONS = ("magic", "version", "short", "length", "crc", "type", "payload")


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE of ``data`` (poly 0x1021, init 0xFFFF)."""
    return binascii.crc_hqx(data, 0xFFFF)


@dataclass(frozen=True)
class Header:
    """The decoded header of a datagram (see the module docstring)."""

    version: int
    type: MsgType
    module: int
    flags: int
    seq: int
    t_capture: float
    t_send: float


# ----------------------------------------------------------------------------- payloads
@dataclass(frozen=True)
class State:
    """The estimate of the target's state in the observer frame and its variances.

    ``x`` = (px [m], py [m], psi [rad], vx [m/s], vy [m/s], r_o [rad/s], r_t [rad/s])
    (tpods_vision.estimation.ekf's first seven states); ``var`` its covariance diagonal
    (NaN while ``initialised`` is false).
    """

    TYPE: ClassVar[MsgType] = MsgType.STATE
    FMT: ClassVar[struct.Struct] = struct.Struct("<BB7d7d")
    target: int
    initialised: bool
    x: tuple[float, ...]
    var: tuple[float, ...]

    def pack(self) -> bytes:
        return self.FMT.pack(self.target, int(self.initialised), *self.x, *self.var)

    @classmethod
    def unpack(cls, b: bytes) -> State:
        v = cls.FMT.unpack(b)
        return cls(v[0], bool(v[1]), tuple(v[2:9]), tuple(v[9:16]))


@dataclass(frozen=True)
class Truth:
    """Ground truth a simulated module sends: true relative state (as State.x) and the
    observer's and target's world poses (x [m], y [m], psi [rad])."""

    TYPE: ClassVar[MsgType] = MsgType.TRUTH
    FMT: ClassVar[struct.Struct] = struct.Struct("<B7d3d3d")
    target: int
    x: tuple[float, ...]
    observer_pose: tuple[float, float, float]
    target_pose: tuple[float, float, float]

    def pack(self) -> bytes:
        return self.FMT.pack(self.target, *self.x, *self.observer_pose, *self.target_pose)

    @classmethod
    def unpack(cls, b: bytes) -> Truth:
        v = cls.FMT.unpack(b)
        return cls(v[0], tuple(v[1:8]), tuple(v[8:11]), tuple(v[11:14]))


@dataclass(frozen=True)
class TagDetection:
    """One tag in one image: id and its 4 corners (u, v) [px] (pixel centres at integers,
    ArUco order)."""

    tag_id: int
    corners: tuple[float, ...]   # u0, v0, u1, v1, u2, v2, u3, v3 (float32 on the wire)


@dataclass(frozen=True)
class Detections:
    """One camera's detections of one frame. ``camera`` at most 15 bytes UTF-8.

    At most ``MAX_TAGS`` tags fit one datagram; the sender sets ``truncated`` when it
    had more.
    """

    TYPE: ClassVar[MsgType] = MsgType.DETECTIONS
    FMT: ClassVar[struct.Struct] = struct.Struct("<16sBB")     # camera, n, truncated
    TAG: ClassVar[struct.Struct] = struct.Struct("<H8f")
    camera: str
    tags: tuple[TagDetection, ...]
    truncated: bool = False

    def pack(self) -> bytes:
        name = self.camera.encode("utf-8")
        if len(name) > 15:
            raise ValueError(f"Detections.camera {self.camera!r} is longer than 15 bytes")
        if len(self.tags) > MAX_TAGS:
            raise ValueError(f"Detections: {len(self.tags)} tags, at most {MAX_TAGS} fit")
        out = [self.FMT.pack(name, len(self.tags), int(self.truncated))]
        out += [self.TAG.pack(t.tag_id, *t.corners) for t in self.tags]
        return b"".join(out)

    @classmethod
    def unpack(cls, b: bytes) -> Detections:
        name, n, trunc = cls.FMT.unpack_from(b)
        if len(b) != cls.FMT.size + n * cls.TAG.size:
            raise struct.error(f"{n} tags do not fill {len(b)} bytes")
        tags = []
        for i in range(n):
            v = cls.TAG.unpack_from(b, cls.FMT.size + i * cls.TAG.size)
            tags.append(TagDetection(v[0], tuple(v[1:])))
        return cls(name.rstrip(b"\0").decode("utf-8"), tuple(tags), bool(trunc))


MAX_TAGS = (MAX_PAYLOAD - Detections.FMT.size) // Detections.TAG.size


KINDS = ("rig", "multi", "single")


@dataclass(frozen=True)
class Candidate:
    """A pose candidate as the EKF uses it: planar (x, y, psi) and its 3x3 covariance
    (row-major, 9 values), and the reprojection RMS [px]."""

    planar: tuple[float, float, float]
    cov3: tuple[float, ...]
    reproj_rms_px: float


@dataclass(frozen=True)
class Measurement:
    """One pose measurement (tpods_vision.vision.measurement.PoseMeasurement's EKF-facing
    part). The header's ``t_capture`` is the capture time; ``t_deliver`` is when the
    flight software handed it to the EKF (capture + processing latency)."""

    TYPE: ClassVar[MsgType] = MsgType.MEASUREMENT
    FMT: ClassVar[struct.Struct] = struct.Struct("<BBHBd")   # target, kind, n_tags, n_cand
    CAND: ClassVar[struct.Struct] = struct.Struct("<3d9dd")
    target: int
    kind: str
    n_tags: int
    t_deliver: float
    candidates: tuple[Candidate, ...]

    def pack(self) -> bytes:
        if len(self.candidates) > 8:
            raise ValueError("Measurement: at most 8 candidates")
        out = [self.FMT.pack(self.target, KINDS.index(self.kind), self.n_tags,
                             len(self.candidates), self.t_deliver)]
        out += [self.CAND.pack(*c.planar, *c.cov3, c.reproj_rms_px) for c in self.candidates]
        return b"".join(out)

    @classmethod
    def unpack(cls, b: bytes) -> Measurement:
        target, kind, n_tags, n, t_del = cls.FMT.unpack_from(b)
        if len(b) != cls.FMT.size + n * cls.CAND.size or kind >= len(KINDS):
            raise struct.error("measurement candidates/kind inconsistent with the length")
        cands = []
        for i in range(n):
            v = cls.CAND.unpack_from(b, cls.FMT.size + i * cls.CAND.size)
            cands.append(Candidate(tuple(v[0:3]), tuple(v[3:12]), v[12]))
        return cls(target, KINDS[kind], n_tags, t_del, tuple(cands))


CONTROL_MODES = ("coast", "track")


@dataclass(frozen=True)
class Control:
    """Controller mode ("coast": no estimate yet, thrusters off; "track") and set point:
    the chaser's desired (x [m], y [m], psi [rad]) in the target frame, and the goal's
    stand-off distance [m]."""

    TYPE: ClassVar[MsgType] = MsgType.CONTROL
    FMT: ClassVar[struct.Struct] = struct.Struct("<B16s3dd")
    mode: str
    controller: str
    setpoint: tuple[float, float, float]
    standoff_m: float

    def pack(self) -> bytes:
        return self.FMT.pack(CONTROL_MODES.index(self.mode),
                             self.controller.encode("utf-8")[:16], *self.setpoint,
                             self.standoff_m)

    @classmethod
    def unpack(cls, b: bytes) -> Control:
        m, name, *rest = cls.FMT.unpack(b)
        if m >= len(CONTROL_MODES):
            raise struct.error(f"control mode {m}")
        return cls(CONTROL_MODES[m], name.rstrip(b"\0").decode("utf-8"), tuple(rest[:3]),
                   rest[3])


@dataclass(frozen=True)
class Thrust:
    """Per thruster (n <= 8): command to the PWM [N], the thrust the EKF was given as its
    known input [N] (float64: replay input), mean thrust over the last control period
    [N], valve-open fraction over it, and the valve states at the instant (bit j)."""

    TYPE: ClassVar[MsgType] = MsgType.THRUST
    HEAD: ClassVar[struct.Struct] = struct.Struct("<BB")
    cmd: tuple[float, ...]
    known: tuple[float, ...]
    mean: tuple[float, ...]
    valve_frac: tuple[float, ...]
    valves: int

    def pack(self) -> bytes:
        n = len(self.cmd)
        if not 0 < n <= 8 or not (len(self.known) == len(self.mean) == len(self.valve_frac)
                                  == n):
            raise ValueError("Thrust: 1..8 thrusters, all arrays of one length")
        return self.HEAD.pack(n, self.valves) + struct.pack(
            f"<{3 * n}d{n}f", *self.cmd, *self.known, *self.mean, *self.valve_frac)

    @classmethod
    def unpack(cls, b: bytes) -> Thrust:
        n, valves = cls.HEAD.unpack_from(b)
        if not 0 < n <= 8:
            raise struct.error(f"thruster count {n}")
        v = struct.unpack_from(f"<{3 * n}d{n}f", b, cls.HEAD.size)
        if len(b) != cls.HEAD.size + 28 * n:
            raise struct.error("thrust payload length")
        return cls(tuple(v[0:n]), tuple(v[n:2 * n]), tuple(v[2 * n:3 * n]),
                   tuple(v[3 * n:4 * n]), valves)


@dataclass(frozen=True)
class Link:
    """The sender's own link statistics: datagrams and bytes sent, send errors, and
    the largest datagram so far [bytes]."""

    TYPE: ClassVar[MsgType] = MsgType.LINK
    FMT: ClassVar[struct.Struct] = struct.Struct("<IQIH")
    sent: int
    bytes_sent: int
    send_errors: int
    max_datagram: int

    def pack(self) -> bytes:
        return self.FMT.pack(self.sent, self.bytes_sent, self.send_errors, self.max_datagram)

    @classmethod
    def unpack(cls, b: bytes) -> Link:
        return cls(*cls.FMT.unpack(b))


@dataclass(frozen=True)
class Gyro:
    """One gyro sample as given to the EKF (``update_gyro``): the observer's calibrated
    z rate [rad/s] (float64, so that a recording replays bit for bit); the sample time
    is the header's t_capture."""

    TYPE: ClassVar[MsgType] = MsgType.GYRO
    FMT: ClassVar[struct.Struct] = struct.Struct("<d")
    rate: float

    def pack(self) -> bytes:
        return self.FMT.pack(self.rate)

    @classmethod
    def unpack(cls, b: bytes) -> Gyro:
        return cls(*cls.FMT.unpack(b))


Payload = State | Truth | Detections | Measurement | Control | Thrust | Link | Gyro
PAYLOADS: dict[MsgType, type] = {c.TYPE: c for c in (State, Truth, Detections, Measurement,
                                                     Control, Thrust, Link, Gyro)}


@dataclass(frozen=True)
class Message:
    """A decoded datagram: header and typed payload."""

    header: Header
    payload: Payload


# ----------------------------------------------------------------------------- codec
def encode(payload: Payload, module: int, seq: int, t_capture: float, t_send: float,
           flags: int = 0) -> bytes:
    """One datagram for ``payload`` (raises ValueError if it would not fit)."""
    body = payload.pack()
    if len(body) > MAX_PAYLOAD:
        raise ValueError(f"{type(payload).__name__} payload of {len(body)} bytes exceeds "
                         f"{MAX_PAYLOAD}")
    if not 0 <= module <= 255:
        raise ValueError(f"module id {module} outside 0..255")
    head = HEADER.pack(MAGIC, PROTOCOL_VERSION, int(payload.TYPE), module, flags, len(body),
                       seq & 0xFFFFFFFF, t_capture, t_send)
    data = head + body
    return data + CRC.pack(crc16(data))


def decode(data: bytes) -> Message:
    """Decode one datagram; raises :class:`DecodeError` naming the first failed check."""
    n = len(data)
    if n < 3 or data[:2] != MAGIC:
        raise DecodeError("magic", "datagram does not start with b'TP'")
    if data[2] != PROTOCOL_VERSION:
        raise DecodeError("version", f"protocol version {data[2]}, this decoder reads "
                          f"{PROTOCOL_VERSION}")
    if n < OVERHEAD:
        raise DecodeError("short", f"{n} bytes, a message has at least {OVERHEAD}")
    _, ver, typ, module, flags, length, seq, t_cap, t_send = HEADER.unpack_from(data)
    if OVERHEAD + length != n:
        raise DecodeError("length", f"header says {length} payload bytes, datagram has "
                          f"{n - OVERHEAD}")
    if crc16(data[:-2]) != CRC.unpack_from(data, n - 2)[0]:
        raise DecodeError("crc", "CRC16 mismatch")
    cls = PAYLOADS.get(typ)
    if cls is None:
        raise DecodeError("type", f"unknown message type {typ}")
    try:
        payload = cls.unpack(data[HEADER_SIZE:n - 2])
    except (struct.error, UnicodeDecodeError) as e:
        raise DecodeError("payload", f"{cls.__name__}: {e}") from None
    return Message(Header(ver, MsgType(typ), module, flags, seq, t_cap, t_send), payload)


def claimed_module(data: bytes) -> int | None:
    """The module id a refused datagram claims in its header, when it has a header of
    this version (magic, known version, >= 28 bytes); None otherwise. A CRC failure
    means this claim is unverified."""
    if len(data) >= HEADER_SIZE and data[:2] == MAGIC and data[2] == PROTOCOL_VERSION:
        return data[4]
    return None
