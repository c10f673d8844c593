"""Write an :class:`EpisodeBatch` as MCAP that opens in Foxglove's 3D panel with no setup.

Messages are protobuf with Foxglove's well-known schemas (the FileDescriptorSets of the
official ``foxglove-schemas-protobuf`` classes), and one small schema of ours for the
numbers a plot wants:

``/map``       ``foxglove.SceneUpdate``: the road (edge and centre line strips, entity
               ``road``) and one cube per obstacle (``obstacle_<i>``), published once per
               episode at its start with lifetime 0 (persistent), deleted at its end.
``/cars``      ``foxglove.SceneUpdate`` every step while a car is on the road: one entity per
               valid car (``car_<a>``, frame ``map``) holding a cube (coloured by role, red
               from the step it crashed or left the road) and a text label above it, its
               policy and alpha (``pemn α=0.2``; the policy alone when it has no alpha),
               with entity metadata ``role``, ``policy`` and ``alpha`` (left out when
               none); a car that leaves is deleted by id on the next step, and everything
               is deleted at the episode's end.
``/tf/car_<a>`` ``foxglove.FrameTransform`` ``map`` -> ``car_<a>`` (the car's centre, on
               the ground) every step it is valid, so a view can follow a car.
``/state/car_<a>`` ``pemn_datagen.CarState`` every step car a is valid: ``timestamp``,
               ``speed`` [m/s] and the applied commands ``accel_cmd`` [m/s^2] and
               ``steer_cmd`` [rad], as in the ``steps`` table (:data:`CAR_STATE_FIELDS`);
               its FileDescriptorSet is in the file, so Foxglove's Plot panel reads it.
``/episode``   ``foxglove.Log`` at each episode's start: id, level, split, outcomes.

Time: every shard starts at :data:`EPOCH_NS`, 2026-01-01T00:00:00Z (a fixed instant, not the
time of the build: the same spec gives the same bytes). Episodes are laid end to end from
there: episode k starts ``GAP_NS`` after episode k - 1 ended (its offset into the shard is
the sum of the earlier episodes' lengths and gaps); step t of an episode is logged at
``start_ns + t * dt_ns`` (log time = publish time = the message timestamps) and its end
(the deletions) at ``start_ns + num_steps * dt_ns``. Each shard thus reads as a recording
that began at midnight on 1 January 2026; every shard starts at the same instant, so open
one shard at a time. Each episode is one chunk, followed by an MCAP Metadata record
``episode`` (episode_id, level, split, map_seed, outcome_<a>, start_ns, end_ns, ...) so an
episode can be found by id (:func:`read_mcap_summary`).

Foxglove: open a shard (a dataset's ``mcap/level-<L>/part-*.mcap``) in the Foxglove app
(desktop or web: Open local file), then import the layout shipped with the package (Layouts
menu, Import from file): :func:`layout_path` gives its path, ``pemn_datagen/data/
foxglove_layout.json``. It holds a 3D panel on ``/map`` and ``/cars``, seen from above and
following ``car_0`` (the first left car; pick another frame, or ``map``, in the panel's
settings), a Plot of ``/state/car_0.speed`` and ``/state/car_1.speed``, and a Log panel on
``/episode``. With more than two cars an episode, add ``/state/car_<a>.speed`` to the plot.

Speed: the ``mcap`` Writer costs ~10 us a message in Python, far too slow for ~2.6
messages an agent-step. Here a numba kernel encodes the map, step and end messages straight
into MCAP Message records (canonical protobuf: the bytes ``SerializeToString`` gives for
the same message), and the container (zstd chunks, message indexes, metadata, summary with
chunk and metadata indexes, CRCs) is assembled here, with ``mcap.records`` for the rare
records. The output is deterministic (no wall-clock time anywhere) and written atomically.
"""

from __future__ import annotations

import math
import os
import struct
import zlib
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import BinaryIO

import numpy as np
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    DataEnd,
    Footer,
    Header,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap_protobuf.schema import build_file_descriptor_set
from numba import types as nt

from .. import __version__
from ..io import atomic_output
from ..jit import njit
from ..sim import codes
from .record import EpisodeBatch

__all__ = ["CAR_STATE_FIELDS", "EPOCH_NS", "GAP_NS", "TOPIC_CARS", "TOPIC_EPISODE", "TOPIC_MAP",
           "car_label", "car_state_descriptor", "layout_path", "read_mcap_summary",
           "state_topic", "tf_topic", "write_mcap"]  # fmt: skip

MAGIC = b"\x89MCAP0\r\n"
EPOCH_NS = 1_767_225_600 * 1_000_000_000  # 2026-01-01T00:00:00Z: every shard's start [ns]
GAP_NS = 1_000_000_000  # idle time between two episodes
GROUP_BYTES = 4 << 20  # episodes are encoded this many (bound) bytes at a time
TOPIC_EPISODE = "/episode"
TOPIC_MAP = "/map"
TOPIC_CARS = "/cars"
MAP_FRAME = "map"
CAR_HEIGHT_M = 1.5
OBSTACLE_HEIGHT_M = 1.0
EDGE_WIDTH_M = 0.2
CENTRE_WIDTH_M = 0.1
LABEL_Z_M = CAR_HEIGHT_M + 1.0  # height of a car's label
LABEL_FONT_PX = 14.0  # label size on screen (scale invariant)
LABEL_RGBA = (1.0, 1.0, 1.0, 1.0)
CAR_STATE = "pemn_datagen.CarState"
#: the fields of a ``/state/car_<a>`` message after its timestamp (field 1), by field number
#: from 2: the ``steps`` columns of the same names
CAR_STATE_FIELDS = ("speed", "accel_cmd", "steer_cmd")
LAYOUT_FILE = "foxglove_layout.json"
# palette rows (r, g, b, a): crashed car, obstacle, road edge, centre line, then by role
RGBA_CRASH, RGBA_OBSTACLE, RGBA_EDGE, RGBA_CENTRE = range(4)
PALETTE = np.array(
    [[0.9, 0.1, 0.1, 1.0], [0.55, 0.55, 0.55, 1.0], [1.0, 1.0, 1.0, 1.0], [1.0, 0.85, 0.2, 1.0]]
)
ROLE_RGBA = {"left": (0.2, 0.55, 1.0, 1.0), "right": (0.15, 0.8, 0.35, 1.0)}
COMPRESSIONS = ("zstd", "lz4", "")
LOG_INFO = 2  # foxglove.Log.Level.INFO
_DELETE_ALL = 1  # foxglove.SceneEntityDeletion.Type.ALL
_MSG_HEADER = 31  # opcode, record length, channel id, sequence, log time, publish time
_MSG_HEAD = struct.Struct("<BQHIQQ")
_MSG_INDEX_HEAD = struct.Struct("<BQHI")


def tf_topic(agent: int) -> str:
    """Topic of agent ``agent``'s frame transforms."""
    return f"/tf/car_{agent}"


def state_topic(agent: int) -> str:
    """Topic of agent ``agent``'s :data:`CAR_STATE` messages (speed, accelerations, steering)."""
    return f"/state/car_{agent}"


def layout_path() -> Path:
    """The Foxglove layout shipped with the package (see the module docstring)."""
    return Path(__file__).with_name(LAYOUT_FILE)


def car_label(policy: str, alpha: float) -> str:
    """The label shown above a car: its policy and alpha (``pemn α=0.2``), or the policy
    alone for one without a personality (alpha NaN)."""
    if alpha != alpha:
        return policy
    return f"{policy} α={float(alpha):.2f}".rstrip("0").rstrip(".")


def car_state_descriptor() -> bytes:
    """The FileDescriptorSet of :data:`CAR_STATE` (with its ``google.protobuf.Timestamp``
    dependency), serialized deterministically: the schema data of the ``/state`` topics."""
    from google.protobuf import descriptor_pb2, timestamp_pb2

    F = descriptor_pb2.FieldDescriptorProto
    ts = descriptor_pb2.FileDescriptorProto()
    timestamp_pb2.DESCRIPTOR.CopyToProto(ts)
    package, name = CAR_STATE.split(".")
    fd = descriptor_pb2.FileDescriptorProto(
        name=f"{package}/{name}.proto", package=package, syntax="proto3",
        dependency=[ts.name],
    )  # fmt: skip
    msg = fd.message_type.add(name=name)
    msg.field.add(name="timestamp", number=1, label=F.LABEL_OPTIONAL, type=F.TYPE_MESSAGE,
                  type_name=".google.protobuf.Timestamp")  # fmt: skip
    for i, field in enumerate(CAR_STATE_FIELDS):
        msg.field.add(name=field, number=i + 2, label=F.LABEL_OPTIONAL, type=F.TYPE_DOUBLE)
    return descriptor_pb2.FileDescriptorSet(file=[ts, fd]).SerializeToString(deterministic=True)


# ------------------------------------------------------------------ protobuf wire kernels
# Canonical proto3 encoding, fields in number order, zero scalars left out (a double is
# "zero" only when all its bits are: -0.0 is written, as upb does). Sizes are computed
# before writing, because a length prefix is a varint.


# explicit signatures: one compiled version each (no literal-argument specializations)
I8, F8 = nt.int64, nt.float64
U8, IA, FA, F2 = nt.uint8[::1], nt.int64[::1], nt.float64[::1], nt.float64[:, ::1]


@njit(I8(I8), cache=True)
def _vsize(v: int) -> int:
    n = 1
    while v >= 128:
        v >>= 7
        n += 1
    return n


@njit(I8(U8, I8, I8), cache=True)
def _put_varint(buf, o, v):
    while v >= 128:
        buf[o] = (v & 127) | 128
        v >>= 7
        o += 1
    buf[o] = v
    return o + 1


@njit(nt.boolean(F8), cache=True)
def _isz(v: float) -> bool:
    return v == 0.0 and math.copysign(1.0, v) > 0.0


@njit(I8(F8), cache=True)
def _dsize(v):
    return 0 if _isz(v) else 9


@njit(I8(I8), cache=True)
def _fsize(n):
    """Size of a length-delimited field (number < 16) with an n-byte payload."""
    return 1 + _vsize(n) + n


@njit(I8(U8, I8, I8, I8), cache=True)
def _put_len(buf, o, field, n):
    buf[o] = (field << 3) | 2
    return _put_varint(buf, o + 1, n)


@njit(I8(U8, I8, I8, F8, FA, U8), cache=True)
def _put_double(buf, o, field, v, f8, u8):
    if _isz(v):
        return o
    buf[o] = (field << 3) | 1
    f8[0] = v
    for i in range(8):
        buf[o + 1 + i] = u8[i]
    return o + 9


@njit(I8(U8, I8, I8), cache=True)
def _put_u64(buf, o, v):
    for i in range(8):
        buf[o + i] = (v >> (8 * i)) & 255
    return o + 8


@njit(I8(I8), cache=True)
def _ts_size(t):
    sec, nsec = t // 1_000_000_000, t % 1_000_000_000
    return (0 if sec == 0 else 1 + _vsize(sec)) + (0 if nsec == 0 else 1 + _vsize(nsec))


@njit(I8(U8, I8, I8, I8), cache=True)
def _put_ts(buf, o, field, t):
    """A google.protobuf.Timestamp field from a time in ns."""
    sec, nsec = t // 1_000_000_000, t % 1_000_000_000
    o = _put_len(buf, o, field, _ts_size(t))
    if sec != 0:
        buf[o] = 8
        o = _put_varint(buf, o + 1, sec)
    if nsec != 0:
        buf[o] = 16
        o = _put_varint(buf, o + 1, nsec)
    return o


@njit(I8(U8, I8, I8, U8, IA, I8), cache=True)
def _put_str(buf, o, field, strs, str_off, k):
    a, b = str_off[k], str_off[k + 1]
    o = _put_len(buf, o, field, b - a)
    for i in range(a, b):
        buf[o] = strs[i]
        o += 1
    return o


@njit(I8(U8, I8, U8, I8), cache=True)
def _copy(buf, o, src, n):
    for i in range(n):
        buf[o + i] = src[i]
    return o + n


@njit(I8(U8, I8, U8, IA, I8), cache=True)
def _copy_part(buf, o, parts, part_off, k):
    """Copy part k of a packed byte array (``parts[part_off[k]:part_off[k + 1]]``)."""
    for i in range(part_off[k], part_off[k + 1]):
        buf[o] = parts[i]
        o += 1
    return o


@njit(I8(IA, I8), cache=True)
def _str_fsize(str_off, k):
    return _fsize(str_off[k + 1] - str_off[k])


@njit(I8(F8, F8, F8), cache=True)
def _vec3_size(x, y, z):
    return _dsize(x) + _dsize(y) + _dsize(z)


@njit(I8(U8, I8, I8, F8, F8, F8, FA, U8), cache=True)
def _put_vec3(buf, o, field, x, y, z, f8, u8):
    o = _put_len(buf, o, field, _vec3_size(x, y, z))
    o = _put_double(buf, o, 1, x, f8, u8)
    o = _put_double(buf, o, 2, y, f8, u8)
    return _put_double(buf, o, 3, z, f8, u8)


@njit(I8(F8, F8), cache=True)
def _quat_size(qz, qw):
    return _dsize(qz) + _dsize(qw)


@njit(I8(U8, I8, I8, F8, F8, FA, U8), cache=True)
def _put_quat(buf, o, field, qz, qw, f8, u8):
    """A yaw-only quaternion (0, 0, qz, qw)."""
    o = _put_len(buf, o, field, _quat_size(qz, qw))
    o = _put_double(buf, o, 3, qz, f8, u8)
    return _put_double(buf, o, 4, qw, f8, u8)


@njit(I8(FA), cache=True)
def _rgba_size(c):
    return _dsize(c[0]) + _dsize(c[1]) + _dsize(c[2]) + _dsize(c[3])


@njit(I8(U8, I8, I8, FA, FA, U8), cache=True)
def _put_rgba(buf, o, field, c, f8, u8):
    o = _put_len(buf, o, field, _rgba_size(c))
    for i in range(4):
        o = _put_double(buf, o, i + 1, c[i], f8, u8)
    return o


@njit(I8(F8, F8, F8, F8, F8), cache=True)
def _pose_size(px, py, pz, qz, qw):
    return _fsize(_vec3_size(px, py, pz)) + _fsize(_quat_size(qz, qw))


@njit(I8(U8, I8, I8, F8, F8, F8, F8, F8, FA, U8), cache=True)
def _put_pose(buf, o, field, px, py, pz, qz, qw, f8, u8):
    o = _put_len(buf, o, field, _pose_size(px, py, pz, qz, qw))
    o = _put_vec3(buf, o, 1, px, py, pz, f8, u8)
    return _put_quat(buf, o, 2, qz, qw, f8, u8)


@njit(I8(F8, F8, F8, F8, F8, F8, F8, F8, FA), cache=True)
def _cube_size(px, py, pz, qz, qw, sx, sy, sz, c):
    return (
        _fsize(_pose_size(px, py, pz, qz, qw))
        + _fsize(_vec3_size(sx, sy, sz))
        + _fsize(_rgba_size(c))
    )


@njit(I8(U8, I8, I8, F8, F8, F8, F8, F8, F8, F8, F8, FA, FA, U8), cache=True)
def _put_cube(buf, o, field, px, py, pz, qz, qw, sx, sy, sz, c, f8, u8):
    o = _put_len(buf, o, field, _cube_size(px, py, pz, qz, qw, sx, sy, sz, c))
    o = _put_pose(buf, o, 1, px, py, pz, qz, qw, f8, u8)
    o = _put_vec3(buf, o, 2, sx, sy, sz, f8, u8)
    return _put_rgba(buf, o, 3, c, f8, u8)


@njit(I8(I8, IA, I8, I8, F8, F8, F8, F8, F8, F8, F8, F8, FA), cache=True)
def _cube_entity_size(t, str_off, k_frame, k_id, px, py, pz, qz, qw, sx, sy, sz, c):
    return (
        _fsize(_ts_size(t))
        + _str_fsize(str_off, k_frame)
        + _str_fsize(str_off, k_id)
        + _fsize(_cube_size(px, py, pz, qz, qw, sx, sy, sz, c))
    )


@njit(I8(U8, I8, I8, I8, U8, IA, I8, I8, F8, F8, F8, F8, F8, F8, F8, F8, FA, FA, U8), cache=True)
def _put_cube_entity(
    buf, o, field, t, strs, str_off, k_frame, k_id, px, py, pz, qz, qw, sx, sy, sz, c, f8, u8
):
    """A SceneEntity (lifetime 0, not frame-locked) holding one cube."""
    n = _cube_entity_size(t, str_off, k_frame, k_id, px, py, pz, qz, qw, sx, sy, sz, c)
    o = _put_len(buf, o, field, n)
    o = _put_ts(buf, o, 1, t)
    o = _put_str(buf, o, 2, strs, str_off, k_frame)
    o = _put_str(buf, o, 3, strs, str_off, k_id)
    return _put_cube(buf, o, 8, px, py, pz, qz, qw, sx, sy, sz, c, f8, u8)


@njit(I8(F2, I8, I8, F8, FA), cache=True)
def _line_size(pts, a, b, width, c):
    """A LINE_STRIP LinePrimitive (type 0 left out) through pts[a:b] at z = 0."""
    n = _fsize(_pose_size(0.0, 0.0, 0.0, 0.0, 1.0)) + _dsize(width) + _fsize(_rgba_size(c))
    for i in range(a, b):
        n += _fsize(_vec3_size(pts[i, 0], pts[i, 1], 0.0))
    return n


@njit(I8(U8, I8, I8, F2, I8, I8, F8, FA, FA, U8), cache=True)
def _put_line(buf, o, field, pts, a, b, width, c, f8, u8):
    o = _put_len(buf, o, field, _line_size(pts, a, b, width, c))
    o = _put_pose(buf, o, 2, 0.0, 0.0, 0.0, 0.0, 1.0, f8, u8)
    o = _put_double(buf, o, 3, width, f8, u8)
    for i in range(a, b):
        o = _put_vec3(buf, o, 5, pts[i, 0], pts[i, 1], 0.0, f8, u8)
    return _put_rgba(buf, o, 6, c, f8, u8)


@njit(I8(U8, I8, I8, I8, I8), cache=True)
def _put_msg_header(buf, o, channel, t, data_len):
    """MCAP Message record header (sequence 0, publish time = log time)."""
    buf[o] = 5
    _put_u64(buf, o + 1, 22 + data_len)
    buf[o + 9] = channel & 255
    buf[o + 10] = channel >> 8
    for i in range(4):
        buf[o + 11 + i] = 0
    _put_u64(buf, o + 15, t)
    _put_u64(buf, o + 23, t)
    return o + _MSG_HEADER


@njit(I8(U8, I8, I8, I8), cache=True)
def _put_delete_all(buf, o, channel, t):
    """A Message record of a SceneUpdate deleting every entity created up to t."""
    d = _fsize(_ts_size(t)) + 2  # SceneEntityDeletion: timestamp, type ALL
    o = _put_msg_header(buf, o, channel, t, _fsize(d))
    o = _put_len(buf, o, 1, d)
    o = _put_ts(buf, o, 1, t)
    buf[o] = 16
    buf[o + 1] = _DELETE_ALL
    return o + 2


@njit(cache=True)
def _encode_batch(
    x, y, yaw, valid, crashed, state, num_steps, start_ns, dt_ns, car_l, car_w, car_h,
    palette, role_rgba, strs, str_off, k_car, k_obs, labels, label_off, lines, line_off, obs,
    obs_off, obs_h, ch_map, ch_cars, ch_tf, ch_state, ep_head, car_room, e0, e1, m0, buf,
    m_time, m_chan, m_off, ep_bytes, ep_msgs,
):  # fmt: skip
    """Encode episodes e0..e1-1's map, per-step and end messages as MCAP Message records
    into ``buf``: one block an episode, ending at ``ep_bytes[e]``, that starts with
    ``ep_head[e]`` bytes left free for the caller. Message i's log time, channel and offset
    in ``buf`` go to ``m_*[i]``, from i = m0 (episode e's end at ``ep_msgs[e]``). Strings are
    ``strs[str_off[k]:str_off[k + 1]]``: 0 is the map frame, 1 the road entity id,
    ``k_car + a`` car a's id and frame, ``k_obs + i`` obstacle i's id. Car a's label parts
    in episode e (encoded protobuf fields) are ``labels[label_off[k]:label_off[k + 1]]``:
    k = 2 (e A + a) its entity metadata, k + 1 its TextPrimitive after the pose. ``state``
    (E, T1, A, len(CAR_STATE_FIELDS)) holds the /state fields; ``car_room`` bounds the bytes
    one valid car adds to a step. Returns the bytes written, or -1 if ``buf`` would
    overflow."""
    f8 = np.zeros(1, np.float64)
    u8 = f8.view(np.uint8)
    A = x.shape[2]
    o = 0
    m = m0
    cap = buf.shape[0]
    crash_c = palette[RGBA_CRASH]
    pz = 0.5 * car_h
    tsb = np.zeros(32, np.uint8)
    idb = np.zeros((A, 160), np.uint8)
    idb_n = np.zeros(A, np.int64)
    tail = np.zeros((A, 2, 96), np.uint8)
    tail_n = np.zeros((A, 2), np.int64)
    px, py, qz, qw = np.zeros(A), np.zeros(A), np.zeros(A), np.zeros(A)
    quat_n, pose_n = np.zeros(A, np.int64), np.zeros(A, np.int64)
    cube_n, ent_n = np.zeros(A, np.int64), np.zeros(A, np.int64)
    text_n, tpose_n = np.zeros(A, np.int64), np.zeros(A, np.int64)
    S = state.shape[3]
    for e in range(e0, e1):
        t0 = start_ns[e]
        o += ep_head[e]
        # ---- the map, at the start
        map_n = 0
        la, lb = line_off[3 * e], line_off[3 * e + 3]
        road_n = _fsize(_ts_size(t0)) + _str_fsize(str_off, 0) + _str_fsize(str_off, 1)
        for j in range(3):
            c = palette[RGBA_EDGE] if j < 2 else palette[RGBA_CENTRE]
            w = EDGE_WIDTH_M if j < 2 else CENTRE_WIDTH_M
            road_n += _fsize(_line_size(lines, line_off[3 * e + j], line_off[3 * e + j + 1], w, c))
        map_n += _fsize(road_n)
        oa, ob = obs_off[e], obs_off[e + 1]
        for i in range(oa, ob):
            h = 0.5 * obs[i, 2]
            map_n += _fsize(
                _cube_entity_size(t0, str_off, 0, k_obs + i - oa, obs[i, 0], obs[i, 1],
                                  0.5 * obs_h, math.sin(h), math.cos(h), obs[i, 3], obs[i, 4],
                                  obs_h, palette[RGBA_OBSTACLE])
            )  # fmt: skip
        if o + _MSG_HEADER + map_n + 64 * (lb - la) > cap:
            return -1
        m_time[m], m_chan[m], m_off[m] = t0, ch_map, o
        m += 1
        o = _put_msg_header(buf, o, ch_map, t0, map_n)
        o = _put_len(buf, o, 2, road_n)
        o = _put_ts(buf, o, 1, t0)
        o = _put_str(buf, o, 2, strs, str_off, 0)
        o = _put_str(buf, o, 3, strs, str_off, 1)
        for j in range(3):
            c = palette[RGBA_EDGE] if j < 2 else palette[RGBA_CENTRE]
            w = EDGE_WIDTH_M if j < 2 else CENTRE_WIDTH_M
            o = _put_line(buf, o, 11, lines, line_off[3 * e + j], line_off[3 * e + j + 1], w, c,
                          f8, u8)  # fmt: skip
        for i in range(oa, ob):
            h = 0.5 * obs[i, 2]
            o = _put_cube_entity(buf, o, 2, t0, strs, str_off, 0, k_obs + i - oa, obs[i, 0],
                                 obs[i, 1], 0.5 * obs_h, math.sin(h), math.cos(h), obs[i, 3],
                                 obs[i, 4], obs_h, palette[RGBA_OBSTACLE], f8, u8)  # fmt: skip
        # ---- the steps. Per-agent templates: the frame + id fields ("map", "car_<a>"; the
        # same bytes serve an entity's frame_id/id and a transform's parent/child), and a
        # cube's size + colour fields, by role colour (0) and crashed (1).
        for a in range(A):
            idb_n[a] = _put_str(idb[a], _put_str(idb[a], 0, 2, strs, str_off, 0), 3, strs,
                                str_off, k_car + a)  # fmt: skip
            for k in range(2):
                c = crash_c if k else role_rgba[a]
                sx, sy = np.float64(car_l[e, a]), np.float64(car_w[e, a])
                tail_n[a, k] = _put_rgba(
                    tail[a, k], _put_vec3(tail[a, k], 0, 2, sx, sy, car_h, f8, u8), 3, c, f8, u8
                )
        T = num_steps[e]
        k_lab = 2 * e * A  # car a's metadata: part k_lab + 2 a, its text tail: k_lab + 2 a + 1
        for t in range(T):
            if o + A * car_room + 256 > cap:
                return -1
            ts = t0 + t * dt_ns
            tsb_n = _put_ts(tsb, 0, 1, ts)  # the timestamp field, shared by every message
            n = 0
            any_msg = False
            for a in range(A):
                if valid[e, t, a]:
                    any_msg = True
                    hy = 0.5 * np.float64(yaw[e, t, a])
                    px[a], py[a], qz[a], qw[a] = x[e, t, a], y[e, t, a], math.sin(hy), math.cos(hy)
                    quat_n[a] = _quat_size(qz[a], qw[a])
                    pose_n[a] = _fsize(_vec3_size(px[a], py[a], pz)) + _fsize(quat_n[a])
                    cube_n[a] = _fsize(pose_n[a]) + tail_n[a, 1 if crashed[e, t, a] else 0]
                    tpose_n[a] = _fsize(_vec3_size(px[a], py[a], LABEL_Z_M)) + _fsize(quat_n[a])
                    k = k_lab + 2 * a
                    text_n[a] = _fsize(tpose_n[a]) + label_off[k + 2] - label_off[k + 1]
                    ent_n[a] = (tsb_n + idb_n[a] + label_off[k + 1] - label_off[k]
                                + _fsize(cube_n[a]) + _fsize(text_n[a]))  # fmt: skip
                    n += _fsize(ent_n[a])
                elif t > 0 and valid[e, t - 1, a]:
                    any_msg = True
                    n += _fsize(tsb_n + _str_fsize(str_off, k_car + a))
            if not any_msg:
                continue
            # /cars: deletions of cars that just left, then a cube per valid car
            m_time[m], m_chan[m], m_off[m] = ts, ch_cars, o
            m += 1
            o = _put_msg_header(buf, o, ch_cars, ts, n)
            for a in range(A):
                if t > 0 and valid[e, t - 1, a] and not valid[e, t, a]:
                    # SceneEntityDeletion, type MATCHING_ID (0: left out)
                    o = _put_len(buf, o, 1, tsb_n + _str_fsize(str_off, k_car + a))
                    o = _copy(buf, o, tsb, tsb_n)
                    o = _put_str(buf, o, 3, strs, str_off, k_car + a)
            for a in range(A):
                if valid[e, t, a]:
                    o = _put_len(buf, o, 2, ent_n[a])
                    o = _copy(buf, o, tsb, tsb_n)
                    o = _copy(buf, o, idb[a], idb_n[a])
                    o = _copy_part(buf, o, labels, label_off, k_lab + 2 * a)  # metadata
                    o = _put_len(buf, o, 8, cube_n[a])
                    o = _put_len(buf, o, 1, pose_n[a])
                    o = _put_vec3(buf, o, 1, px[a], py[a], pz, f8, u8)
                    o = _put_quat(buf, o, 2, qz[a], qw[a], f8, u8)
                    k = 1 if crashed[e, t, a] else 0
                    o = _copy(buf, o, tail[a, k], tail_n[a, k])
                    o = _put_len(buf, o, 13, text_n[a])  # the label, above the car
                    o = _put_len(buf, o, 1, tpose_n[a])
                    o = _put_vec3(buf, o, 1, px[a], py[a], LABEL_Z_M, f8, u8)
                    o = _put_quat(buf, o, 2, qz[a], qw[a], f8, u8)
                    o = _copy_part(buf, o, labels, label_off, k_lab + 2 * a + 1)
            # /tf/car_<a>: FrameTransform map -> car_<a>, on the ground
            for a in range(A):
                if not valid[e, t, a]:
                    continue
                n = tsb_n + idb_n[a] + _fsize(_vec3_size(px[a], py[a], 0.0)) + _fsize(quat_n[a])
                m_time[m], m_chan[m], m_off[m] = ts, ch_tf[a], o
                m += 1
                o = _put_msg_header(buf, o, ch_tf[a], ts, n)
                o = _copy(buf, o, tsb, tsb_n)
                o = _copy(buf, o, idb[a], idb_n[a])
                o = _put_vec3(buf, o, 4, px[a], py[a], 0.0, f8, u8)
                o = _put_quat(buf, o, 5, qz[a], qw[a], f8, u8)
            # /state/car_<a>: CarState, the timestamp then the fields in number order
            for a in range(A):
                if not valid[e, t, a]:
                    continue
                n = tsb_n
                for i in range(S):
                    n += _dsize(np.float64(state[e, t, a, i]))
                m_time[m], m_chan[m], m_off[m] = ts, ch_state[a], o
                m += 1
                o = _put_msg_header(buf, o, ch_state[a], ts, n)
                o = _copy(buf, o, tsb, tsb_n)
                for i in range(S):
                    o = _put_double(buf, o, i + 2, np.float64(state[e, t, a, i]), f8, u8)
        # ---- the end: delete everything on both scene topics
        if o + 256 > cap:
            return -1
        te = t0 + T * dt_ns
        for ch in (ch_map, ch_cars):
            m_time[m], m_chan[m], m_off[m] = te, ch, o
            m += 1
            o = _put_delete_all(buf, o, ch, te)
        ep_bytes[e] = o
        ep_msgs[e] = m
    return o


# ------------------------------------------------------------------------- container
def _build(rec) -> bytes:
    """The bytes of one ``mcap.records`` record."""
    rb = RecordBuilder()
    rec.write(rb)
    return rb.end()


def _message_record(channel: int, t: int, data: bytes) -> bytes:
    """A Message record logged and published at t (sequence 0)."""
    return _MSG_HEAD.pack(Opcode.MESSAGE, 22 + len(data), channel, 0, t, t) + data


def _compressor(compression: str, level: int | None) -> Callable[[bytes], bytes]:
    """The one-shot chunk compressor for an MCAP compression name."""
    if compression == "zstd":
        import zstandard

        return zstandard.ZstdCompressor(level=3 if level is None else level).compress
    if compression == "lz4":
        import lz4.frame

        lvl = 0 if level is None else level
        return lambda data: lz4.frame.compress(data, compression_level=lvl)
    if compression == "":
        return bytes
    raise ValueError(f"compression must be one of {COMPRESSIONS}, not {compression!r}")


class _Out:
    """A binary stream that tracks its offset and the data-section CRC."""

    def __init__(self, f: BinaryIO) -> None:
        self.f = f
        self.pos = 0
        self.crc = 0

    def write(self, data: bytes | memoryview) -> int:
        start = self.pos
        self.f.write(data)
        self.crc = zlib.crc32(data, self.crc)
        self.pos += len(data)
        return start


def _groups(bound: np.ndarray, limit: int) -> list[tuple[int, int]]:
    """Split episodes into consecutive groups of at most ``limit`` bytes (or one episode)."""
    out, g0, acc = [], 0, 0
    for e, n in enumerate(bound.tolist()):
        if e > g0 and acc + n > limit:
            out.append((g0, e))
            g0, acc = e, 0
        acc += n
    if len(bound):
        out.append((g0, len(bound)))
    return out


def _metadata_record(name: str, data: dict[str, str]) -> bytes:
    """A Metadata record (what ``mcap.records.Metadata.write`` gives, in one ``pack``)."""
    parts = [x.encode() for kv in data.items() for x in kv]
    fmt = "".join(f"I{len(p)}s" for p in parts)
    body = struct.pack("<" + fmt, *[v for p in parts for v in (len(p), p)])
    raw = name.encode()
    rec = struct.pack(f"<I{len(raw)}sI", len(raw), raw, len(body)) + body
    return struct.pack("<BQ", Opcode.METADATA, len(rec)) + rec


def _chunk_index_record(
    t_lo: int,
    t_hi: int,
    offset: int,
    length: int,
    idx: dict[int, int],
    idx_len: int,
    compression: str,
    packed: int,
    size: int,
) -> bytes:
    """A ChunkIndex record (what ``mcap.records.ChunkIndex.write`` gives)."""
    comp = compression.encode()
    rec = struct.pack("<QQQQI", t_lo, t_hi, offset, length, 10 * len(idx))
    rec += b"".join(struct.pack("<HQ", c, o) for c, o in idx.items())
    rec += struct.pack(f"<QI{len(comp)}sQQ", idx_len, len(comp), comp, packed, size)
    return struct.pack("<BQ", Opcode.CHUNK_INDEX, len(rec)) + rec


def _write_chunk(out: _Out, data: bytes | memoryview, t_lo: int, t_hi: int, compression: str,
                 compress: Callable[[bytes], bytes]) -> tuple[int, int, int]:  # fmt: skip
    """Write one Chunk record; returns (offset, record length, compressed size)."""
    packed = compress(data)
    comp = compression.encode()
    head = struct.pack("<BQQQQI", Opcode.CHUNK, 8 + 8 + 8 + 4 + 4 + len(comp) + 8 + len(packed),
                       t_lo, t_hi, len(data), zlib.crc32(data))  # fmt: skip
    head += struct.pack("<I", len(comp)) + comp + struct.pack("<Q", len(packed))
    start = out.write(head)
    out.write(packed)
    return start, out.pos - start, len(packed)


def _outcome_name(code: int, present: bool) -> str:
    """Engine status code at the end -> "goal", "collision", ... ("absent": no car)."""
    return codes.OUTCOME_NAMES[int(code)] if present else "absent"


def _episode_info(b: EpisodeBatch, e: int, start: int, end: int) -> dict[str, str]:
    """Episode e's Metadata record: ids, level, split, times [ns], per-agent outcomes."""
    info = {
        "episode_id": b.episode_id[e],
        "level": str(b.level),
        "split": b.split,
        "map_seed": str(int(b.map_seed[e])),
        "geometry": b.maps[e].geometry,
        "num_steps": str(int(b.num_steps[e])),
        "dt_s": repr(float(b.dt)),
        "start_ns": str(start),
        "end_ns": str(end),
    }
    for a in range(b.num_agents):
        info[f"role_{a}"] = str(b.role[a])
        info[f"policy_{a}"] = b.policy[a]
        info[f"alpha_{a}"] = repr(float(b.alpha[e, a]))
        info[f"outcome_{a}"] = _outcome_name(b.outcome[e, a], bool(b.present[e, a]))
        info[f"outcome_step_{a}"] = str(int(b.outcome_step[e, a]))
    return info


def _packed(parts: list[bytes]) -> tuple[np.ndarray, np.ndarray]:
    """Byte strings packed for the kernel: bytes and offsets (part k is
    ``bytes[off[k]:off[k + 1]]``)."""
    off = np.zeros(len(parts) + 1, np.int64)
    off[1:] = np.cumsum([len(p) for p in parts])
    return np.frombuffer(b"".join(parts) or b"\0", np.uint8).copy(), off


def _strings(parts: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """UTF-8 strings packed for the kernel (see :func:`_packed`)."""
    return _packed([p.encode() for p in parts])


def _label_parts(b: EpisodeBatch) -> list[bytes]:
    """Per episode and car (e A + a), two encoded parts of its ``/cars`` entity: the
    metadata fields (role, policy, alpha) and the label's TextPrimitive after its pose."""
    from foxglove_schemas_protobuf.Color_pb2 import Color
    from foxglove_schemas_protobuf.KeyValuePair_pb2 import KeyValuePair
    from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
    from foxglove_schemas_protobuf.TextPrimitive_pb2 import TextPrimitive

    colour = Color(r=LABEL_RGBA[0], g=LABEL_RGBA[1], b=LABEL_RGBA[2], a=LABEL_RGBA[3])
    parts = []
    for e in range(b.num_episodes):
        for a in range(b.num_agents):
            alpha = float(b.alpha[e, a])
            meta = [("role", str(b.role[a])), ("policy", b.policy[a])]
            if alpha == alpha:
                meta.append(("alpha", f"{alpha:.6g}"))
            ent = SceneEntity(metadata=[KeyValuePair(key=k, value=v) for k, v in meta])
            text = TextPrimitive(billboard=True, font_size=LABEL_FONT_PX, scale_invariant=True,
                                 color=colour, text=car_label(b.policy[a], alpha))  # fmt: skip
            parts += [ent.SerializeToString(), text.SerializeToString()]
    return parts


def write_mcap(
    batch: EpisodeBatch,
    path: str | os.PathLike[str],
    compression: str = "zstd",
    level: int | None = None,
    start_ns: int = EPOCH_NS,
    durable: bool = True,
) -> dict:
    """Write ``batch`` to ``path`` as MCAP (see the module docstring), atomically and
    deterministically. ``compression``: "zstd" (default, level 3), "lz4" or "" (none);
    ``start_ns``: log time of the first episode's start (default :data:`EPOCH_NS`,
    2026-01-01T00:00:00Z). Returns counts: messages, episodes, agent_steps
    (``batch.agent_steps()``), car_frames (valid rows: one FrameTransform, one cube and one
    CarState each), chunks, bytes."""
    b = batch
    E, _, A = b.steps["x"].shape
    compress = _compressor(compression, level)
    dt_ns = int(round(b.dt * 1e9))
    n_steps = b.num_steps.astype(np.int64)
    starts = start_ns + np.concatenate([[0], np.cumsum(n_steps * dt_ns + GAP_NS)[:-1]])
    starts = starts.astype(np.int64)
    valid = np.ascontiguousarray(b.steps["valid"])
    hit = b.steps["collided"] | b.steps["offroad"]
    crashed = np.logical_or.accumulate(hit, axis=1)

    # static geometry, ragged over episodes
    lines, line_off = [], [0]
    obs, obs_off = [], [0]
    for m in b.maps:
        left, right = m.edges()
        for pl in (left, right, m.centerline):
            lines.append(np.asarray(pl, np.float64))
            line_off.append(line_off[-1] + len(pl))
        obs.append(np.asarray(m.obstacles, np.float64).reshape(-1, 5))
        obs_off.append(obs_off[-1] + len(obs[-1]))
    lines_a = np.concatenate(lines) if lines else np.zeros((0, 2))
    obs_a = np.concatenate(obs) if obs else np.zeros((0, 5))
    max_obs = max((len(o) for o in obs), default=0)
    names = [MAP_FRAME, "road"] + [f"car_{a}" for a in range(A)]
    names += [f"obstacle_{i}" for i in range(max_obs)]
    strs, str_off = _strings(names)
    role_rgba = np.array([ROLE_RGBA.get(str(r), (0.8, 0.8, 0.8, 1.0)) for r in b.role],
                         np.float64).reshape(A, 4)  # fmt: skip
    label_parts = _label_parts(b)
    labels, label_off = _packed(label_parts)
    state = np.ascontiguousarray(np.stack([b.steps[c] for c in CAR_STATE_FIELDS], axis=-1))

    # schemas and channels
    schema_data = [
        (c.DESCRIPTOR.full_name, build_file_descriptor_set(c).SerializeToString(deterministic=True))
        for c in (Log, SceneUpdate, FrameTransform)
    ] + [(CAR_STATE, car_state_descriptor())]
    schemas = [
        Schema(id=i + 1, name=name, encoding=SchemaEncoding.Protobuf, data=data)
        for i, (name, data) in enumerate(schema_data)
    ]
    topics = [(TOPIC_EPISODE, 1), (TOPIC_MAP, 2), (TOPIC_CARS, 2)]
    topics += [(tf_topic(a), 3) for a in range(A)]
    topics += [(state_topic(a), 4) for a in range(A)]
    channels = [
        Channel(id=i + 1, topic=t, message_encoding=MessageEncoding.Protobuf, schema_id=s,
                metadata={})
        for i, (t, s) in enumerate(topics)
    ]  # fmt: skip
    ch_log, ch_map, ch_cars = 1, 2, 3
    ch_tf = np.arange(4, 4 + A, dtype=np.int64)
    ch_state = np.arange(4 + A, 4 + 2 * A, dtype=np.int64)

    # one /episode Log record an episode, placed at the start of its block
    infos = [
        _episode_info(b, e, int(starts[e]), int(starts[e] + n_steps[e] * dt_ns)) for e in range(E)
    ]
    heads = []
    for e, info in enumerate(infos):
        log = Log(level=LOG_INFO, name="pemn_datagen.episode", message=_log_text(info))
        log.timestamp.FromNanoseconds(int(starts[e]))
        heads.append(_message_record(ch_log, int(starts[e]), log.SerializeToString()))
    ep_head = np.array([len(h) for h in heads], np.int64)

    # encode everything else, a group of episodes at a time into one reused buffer
    n_pts = np.diff(np.asarray(line_off)[::3])
    valid_e = valid.sum(axis=(1, 2))
    n_valid = int(valid_e.sum())
    # bytes a valid car adds to a step at most: cube entity, frame transform and state
    # (~400 together), its label parts
    car_room = 512 + max((len(p) for p in label_parts), default=0) * 2
    bound = car_room * valid_e + (64 + 48 * A) * n_steps + 40 * n_pts
    bound += 320 * np.diff(obs_off) + ep_head + 512
    groups = _groups(bound, GROUP_BYTES)
    cap = max((int(bound[g0:g1].sum()) for g0, g1 in groups), default=0) + car_room * A + 4096
    buf = np.empty(cap, np.uint8)
    view = memoryview(buf)
    n_msg = 2 * n_valid + int(n_steps.sum()) + 3 * E
    m_time = np.empty(n_msg, np.int64)
    m_chan = np.empty(n_msg, np.int64)
    m_off = np.empty(n_msg, np.int64)
    ep_bytes = np.zeros(E, np.int64)
    ep_msgs = np.zeros(E, np.int64)
    args = (
        b.steps["x"], b.steps["y"], b.steps["yaw"], valid, crashed, state, b.num_steps,
        starts, dt_ns, b.length, b.width, CAR_HEIGHT_M, PALETTE, role_rgba, strs, str_off, 2,
        2 + A, labels, label_off, lines_a, np.asarray(line_off, np.int64), obs_a,
        np.asarray(obs_off, np.int64), OBSTACLE_HEIGHT_M, ch_map, ch_cars, ch_tf, ch_state,
        ep_head, car_room,
    )  # fmt: skip

    def blocks() -> Iterator[tuple[int, memoryview, int, int, int]]:
        """(episode, its chunk's records, their offset in buf, first and end message)."""
        m0 = 0
        for g0, g1 in groups:
            used = _encode_batch(*args, g0, g1, m0, buf, m_time, m_chan, m_off, ep_bytes,
                                 ep_msgs)  # fmt: skip
            if used < 0:
                raise RuntimeError("write_mcap: encode buffer too small (a bug)")
            b0 = 0
            for e in range(g0, g1):
                b1, m1 = int(ep_bytes[e]), int(ep_msgs[e])
                buf[b0 : b0 + ep_head[e]] = np.frombuffer(heads[e], np.uint8)
                yield e, view[b0:b1], b0, m0, m1
                b0, m0 = b1, m1

    counts = np.zeros(len(channels) + 1, np.int64)
    chunk_index: list[bytes] = []
    meta_index: list[MetadataIndex] = []
    path = Path(path)
    with atomic_output(path, durable=durable) as tmp, open(tmp, "wb") as f:
        out = _Out(f)
        out.write(MAGIC)
        out.write(_build(Header(profile="", library=f"pemn-datagen/{__version__}")))
        for rec in (*schemas, *channels):
            out.write(_build(rec))
        for e, data, b0, m0, m1 in blocks():
            t0, te = int(starts[e]), int(starts[e] + n_steps[e] * dt_ns)
            c_off, c_len, c_size = _write_chunk(out, data, t0, te, compression, compress)
            # message indexes, one per channel in the chunk, in channel order
            chan = np.concatenate([[ch_log], m_chan[m0:m1]])
            order = np.argsort(chan, kind="stable")
            per = np.bincount(chan, minlength=len(counts))
            counts += per
            entries = np.empty((len(chan), 2), "<u8")
            entries[0] = t0, 0
            entries[1:, 0], entries[1:, 1] = m_time[m0:m1], m_off[m0:m1] - b0
            entries = entries[order]
            idx_start = out.pos
            idx_offsets = {}
            lo = 0
            for cid in np.flatnonzero(per).tolist():
                k = int(per[cid])
                idx_offsets[cid] = out.write(
                    _MSG_INDEX_HEAD.pack(Opcode.MESSAGE_INDEX, 6 + 16 * k, cid, 16 * k)
                    + entries[lo : lo + k].tobytes()
                )
                lo += k
            chunk_index.append(
                _chunk_index_record(t0, te, c_off, c_len, idx_offsets, out.pos - idx_start,
                                    compression, c_size, len(data))
            )  # fmt: skip
            md = _metadata_record("episode", infos[e])
            meta_index.append(MetadataIndex(offset=out.write(md), length=len(md), name="episode"))
        out.write(_build(DataEnd(data_section_crc=out.crc)))

        # summary: schemas, channels, statistics, chunk and metadata indexes, offsets
        summary_start = out.pos
        sections: list[tuple[int, bytes]] = [
            (Opcode.SCHEMA, b"".join(_build(s) for s in schemas)),
            (Opcode.CHANNEL, b"".join(_build(c) for c in channels)),
        ]
        n_messages = int(counts.sum())
        stats = Statistics(
            message_count=n_messages, schema_count=len(schemas), channel_count=len(channels),
            attachment_count=0, metadata_count=E, chunk_count=E,
            message_start_time=int(starts[0]) if E else 0,
            message_end_time=int(starts[-1] + n_steps[-1] * dt_ns) if E else 0,
            channel_message_counts={c.id: int(counts[c.id]) for c in channels},
        )  # fmt: skip
        sections.append((Opcode.STATISTICS, _build(stats)))
        sections.append((Opcode.CHUNK_INDEX, b"".join(chunk_index)))
        sections.append((Opcode.METADATA_INDEX, b"".join(_build(m) for m in meta_index)))
        summary = b""
        offsets = b""
        for opcode, data_ in sections:
            if data_:
                offsets += _build(SummaryOffset(group_opcode=opcode,
                                                group_start=summary_start + len(summary),
                                                group_length=len(data_)))  # fmt: skip
                summary += data_
        offset_start = summary_start + len(summary)
        summary += offsets
        footer_head = struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, offset_start)
        crc = zlib.crc32(footer_head, zlib.crc32(summary))
        f.write(summary)
        f.write(_build(Footer(summary_start=summary_start, summary_offset_start=offset_start,
                              summary_crc=crc)))  # fmt: skip
        f.write(MAGIC)
        f.flush()
        size = f.tell()
    return {
        "messages": n_messages,
        "episodes": E,
        "agent_steps": b.agent_steps(),
        "car_frames": n_valid,
        "chunks": E,
        "bytes": size,
    }


def _log_text(info: dict[str, str]) -> str:
    """The /episode log line: id, level, split, map seed, steps, outcome of each car."""
    outcomes = " ".join(
        f"car_{a}={info[f'outcome_{a}']}" for a in range(sum(k.startswith("role_") for k in info))
    )
    return (
        f"episode {info['episode_id']}: level {info['level']}, {info['split']}, "
        f"map_seed {info['map_seed']}, {info['num_steps']} steps; {outcomes}"
    )


def read_mcap_summary(path: str | os.PathLike[str]) -> dict:
    """Summary of an MCAP file from its summary section and metadata: episode ids (in file
    order), per-episode metadata, message counts per topic, schema per topic, total
    messages, chunks, time range [ns]."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        if summary is None or summary.statistics is None:
            raise ValueError(f"{path}: MCAP file has no summary statistics")
        episodes = [dict(m.metadata) for m in reader.iter_metadata() if m.name == "episode"]
    st = summary.statistics
    topic_counts = {
        ch.topic: int(st.channel_message_counts.get(cid, 0)) for cid, ch in summary.channels.items()
    }
    schema_of = {ch.topic: summary.schemas[ch.schema_id].name for ch in summary.channels.values()}
    return {
        "episode_ids": [m["episode_id"] for m in episodes],
        "episodes": episodes,
        "topic_counts": topic_counts,
        "schemas": schema_of,
        "messages": int(st.message_count),
        "chunks": int(st.chunk_count),
        "start_ns": int(st.message_start_time),
        "end_ns": int(st.message_end_time),
    }
