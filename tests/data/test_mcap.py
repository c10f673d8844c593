"""MCAP writer: every message decodes against its declared schema, times (from the fixed
2026 epoch), positions, labels, car states, deletions, metadata, container indexes and CRCs,
determinism, atomic writes, and the shipped Foxglove layout."""

from __future__ import annotations

import datetime
import hashlib
import json
import math
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from mcap.reader import NonSeekingReader, make_reader
from mcap.records import Chunk, MessageIndex
from mcap.stream_reader import StreamReader, get_chunk_data_stream
from mcap_protobuf.decoder import DecoderFactory
from mcap_protobuf.schema import build_file_descriptor_set

from pemn_datagen.data import mcap_writer as W
from pemn_datagen.data.record import EpisodeBatch, record
from pemn_datagen.sim.rollout import held_out_maps
from pemn_datagen.sim.rule import RuleDriver

WELL_KNOWN = {"foxglove.SceneUpdate", "foxglove.FrameTransform", "foxglove.Log"}
SCHEMAS = WELL_KNOWN | {W.CAR_STATE}


def _full_throttle(eng) -> np.ndarray:
    """Both cars straight ahead at full acceleration: crashes and off-road exits."""
    a = np.zeros((eng.num_envs, eng.num_agents, 2), np.float32)
    a[..., 0] = 1.0
    return a


@pytest.fixture(scope="module")
def batches(smoke) -> dict[str, EpisodeBatch]:
    rule = record(
        smoke, 1, "train", held_out_maps(smoke, 1, 5, split="train"), RuleDriver(), np.nan,
        ["rule"] * 2, [""] * 2, [f"L1-train-{i:07d}" for i in range(5)], threads=1,
    )  # fmt: skip
    crash = record(
        smoke, 3, "val", held_out_maps(smoke, 3, 3, split="val"), _full_throttle, np.nan,
        ["straight"] * 2, [""] * 2, [f"L3-val-{i:07d}" for i in range(3)], threads=1,
    )  # fmt: skip
    assert (crash.steps["collided"] | crash.steps["offroad"]).any()
    return {"rule": rule, "crash": crash}


@pytest.fixture(scope="module")
def written(batches, tmp_path_factory) -> dict[str, tuple[EpisodeBatch, Path, dict]]:
    d = tmp_path_factory.mktemp("mcap")
    out = {}
    for name, b in batches.items():
        path = d / f"{name}.mcap"
        out[name] = (b, path, W.write_mcap(b, path))
    return out


def _decoded(path: Path) -> list[tuple]:
    """(topic, schema name, Message record, decoded message) of every message, file order,
    each decoded with the FileDescriptorSet stored in the file (not the installed classes)."""
    with open(path, "rb") as f:
        reader = NonSeekingReader(f, validate_crcs=True, decoder_factories=[DecoderFactory()])
        return [
            (ch.topic, sch.name, msg, dec)
            for sch, ch, msg, dec in reader.iter_decoded_messages(log_time_order=False)
        ]


@pytest.fixture(scope="module")
def decoded(written) -> dict[str, list[tuple]]:
    return {name: _decoded(path) for name, (_, path, _) in written.items()}


def _ns(ts) -> int:
    return ts.seconds * 1_000_000_000 + ts.nanos


def _episodes(b: EpisodeBatch) -> tuple[np.ndarray, np.ndarray, int]:
    dt_ns = int(round(b.dt * 1e9))
    starts, t = [], W.EPOCH_NS
    for n in b.num_steps:
        starts.append(t)
        t += int(n) * dt_ns + W.GAP_NS
    starts = np.array(starts, np.int64)
    return starts, starts + b.num_steps.astype(np.int64) * dt_ns, dt_ns


def _locate(b: EpisodeBatch, t: int) -> tuple[int, int]:
    """(episode, step) of log time t; step = num_steps at the episode's end."""
    starts, ends, dt_ns = _episodes(b)
    e = int(np.searchsorted(starts, t, side="right") - 1)
    assert starts[e] <= t <= ends[e], "a message between two episodes"
    step, rem = divmod(t - int(starts[e]), dt_ns)
    assert rem == 0, "log time is not start + step * dt"
    return e, step


@pytest.mark.parametrize("name", ["rule", "crash"])
def test_schemas_topics_and_decoding(written, decoded, name):
    b, path, counts = written[name]
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert {s.name for s in summary.schemas.values()} == SCHEMAS
    for s in summary.schemas.values():
        assert s.encoding == "protobuf"
    official = {
        c.DESCRIPTOR.full_name: build_file_descriptor_set(c).SerializeToString()
        for c in (SceneUpdate, FrameTransform, Log)
    }
    official[W.CAR_STATE] = W.car_state_descriptor()
    for s in summary.schemas.values():
        assert s.data == official[s.name]
    want = {W.TOPIC_MAP: "foxglove.SceneUpdate", W.TOPIC_CARS: "foxglove.SceneUpdate",
            W.TOPIC_EPISODE: "foxglove.Log"}  # fmt: skip
    want.update({W.tf_topic(a): "foxglove.FrameTransform" for a in range(b.num_agents)})
    want.update({W.state_topic(a): W.CAR_STATE for a in range(b.num_agents)})
    got = {ch.topic: summary.schemas[ch.schema_id].name for ch in summary.channels.values()}
    assert got == want
    assert all(ch.message_encoding == "protobuf" for ch in summary.channels.values())
    msgs = decoded[name]
    assert len(msgs) == counts["messages"] == summary.statistics.message_count
    assert counts["episodes"] == b.num_episodes and counts["bytes"] == path.stat().st_size
    assert counts["agent_steps"] == b.agent_steps()
    assert (
        counts["car_frames"]
        == b.steps["valid"].sum()
        == len([t for t, *_ in msgs if t.startswith("/tf/")])
    )
    for topic, schema, msg, dec in msgs:
        assert schema == want[topic] == dec.DESCRIPTOR.full_name
        # the hand encoding is canonical protobuf, field for field
        assert dec.SerializeToString(deterministic=True) == msg.data
    # the indexed (seeking) reader sees the same messages as the stream reader
    with open(path, "rb") as f:
        seek = [(c.topic, m.log_time, m.data) for _, c, m in make_reader(f).iter_messages()]
    assert sorted(seek) == sorted((t, m.log_time, m.data) for t, _, m, _ in msgs)


@pytest.mark.parametrize("name", ["rule", "crash"])
def test_log_times(written, decoded, name):
    b, _, _ = written[name]
    starts, ends, dt_ns = _episodes(b)
    times = [m.log_time for _, _, m, _ in decoded[name]]
    assert times == sorted(times)
    assert starts[0] == W.EPOCH_NS and np.all(starts[1:] - ends[:-1] == W.GAP_NS)
    for topic, _, msg, dec in decoded[name]:
        assert msg.publish_time == msg.log_time
        e, step = _locate(b, msg.log_time)
        assert step <= b.num_steps[e]
        if topic.startswith(("/tf/", "/state/")) or topic == W.TOPIC_EPISODE:
            assert _ns(dec.timestamp) == msg.log_time
        else:
            for x in (*dec.entities, *dec.deletions):
                assert _ns(x.timestamp) == msg.log_time


@pytest.mark.parametrize("name", ["rule", "crash"])
def test_cars_match_batch(written, decoded, name):
    b, _, _ = written[name]
    s = b.steps
    valid = s["valid"]
    crashed = np.logical_or.accumulate(s["collided"] | s["offroad"], axis=1)
    seen_tf = np.zeros_like(valid)
    seen_cube = np.zeros_like(valid)
    for topic, _, msg, dec in decoded[name]:
        e, t = _locate(b, msg.log_time)
        if topic.startswith("/tf/"):
            a = int(topic.rsplit("_", 1)[1])
            assert (dec.parent_frame_id, dec.child_frame_id) == ("map", f"car_{a}")
            assert valid[e, t, a] and not seen_tf[e, t, a]
            seen_tf[e, t, a] = True
            tr, q = dec.translation, dec.rotation
            assert (tr.x, tr.y, tr.z) == (float(s["x"][e, t, a]), float(s["y"][e, t, a]), 0.0)
            assert (q.x, q.y) == (0.0, 0.0)
            assert math.isclose(q.z * q.z + q.w * q.w, 1.0, rel_tol=1e-12)
            d = 2 * math.atan2(q.z, q.w) - float(s["yaw"][e, t, a])
            assert abs(math.remainder(d, 2 * math.pi)) < 1e-9
        elif topic == W.TOPIC_CARS and t < b.num_steps[e]:
            ids = set()
            for ent in dec.entities:
                a = int(ent.id.rsplit("_", 1)[1])
                ids.add(a)
                assert ent.frame_id == "map" and not ent.frame_locked
                assert (ent.lifetime.seconds, ent.lifetime.nanos) == (0, 0)
                (cube,) = ent.cubes
                p = cube.pose.position
                assert (p.x, p.y) == (float(s["x"][e, t, a]), float(s["y"][e, t, a]))
                assert p.z == pytest.approx(W.CAR_HEIGHT_M / 2)
                assert (cube.size.x, cube.size.y) == (b.length[e, a], b.width[e, a])
                rgba = (cube.color.r, cube.color.g, cube.color.b, cube.color.a)
                expect = W.PALETTE[W.RGBA_CRASH] if crashed[e, t, a] else W.ROLE_RGBA[b.role[a]]
                assert rgba == pytest.approx(tuple(expect))
                seen_cube[e, t, a] = True
            assert ids == set(np.flatnonzero(valid[e, t]).tolist())
            # a car that left the road on this step is deleted by id
            left = set()
            if t > 0:
                left = set(np.flatnonzero(valid[e, t - 1] & ~valid[e, t]).tolist())
            assert {d.id for d in dec.deletions} == {f"car_{a}" for a in left}
            assert all(d.type == d.MATCHING_ID for d in dec.deletions)
    assert np.array_equal(seen_tf, valid) and np.array_equal(seen_cube, valid)
    if name == "crash":
        assert (crashed & valid).any()


@pytest.mark.parametrize("name", ["rule", "crash"])
def test_map_once_and_deletions_at_episode_end(written, decoded, name):
    b, _, _ = written[name]
    starts, ends, _ = _episodes(b)
    scene = [(t, m.log_time, d) for t, _, m, d in decoded[name] if t in (W.TOPIC_MAP, W.TOPIC_CARS)]
    maps = [(lt, d) for t, lt, d in scene if t == W.TOPIC_MAP and d.entities]
    assert [lt for lt, _ in maps] == starts.tolist()  # once per episode, at its start
    for e, (_, d) in enumerate(maps):
        m = b.maps[e]
        by_id = {ent.id: ent for ent in d.entities}
        assert set(by_id) == {"road"} | {f"obstacle_{i}" for i in range(len(m.obstacles))}
        for ent in d.entities:
            assert ent.frame_id == "map"
            assert (ent.lifetime.seconds, ent.lifetime.nanos) == (0, 0)  # persistent
        left, right = m.edges()
        lines = by_id["road"].lines
        assert len(lines) == 3
        for line, pts in zip(lines, (left, right, m.centerline), strict=True):
            assert line.type == line.LINE_STRIP
            assert np.array_equal([(p.x, p.y) for p in line.points], pts)
        for i, (cx, cy, yaw, ln, wd) in enumerate(m.obstacles):
            cube = by_id[f"obstacle_{i}"].cubes[0]
            assert (cube.pose.position.x, cube.pose.position.y) == (cx, cy)
            assert (cube.size.x, cube.size.y) == (ln, wd)
            q = cube.pose.orientation
            assert abs(math.remainder(2 * math.atan2(q.z, q.w) - yaw, 2 * math.pi)) < 1e-12
    # at each episode's end: one "delete all" per scene topic (and no message logged
    # between episodes: see test_log_times)
    for end in ends.tolist():
        last = [(t, d) for t, lt, d in scene if lt == end]
        assert sorted(t for t, _ in last) == sorted([W.TOPIC_MAP, W.TOPIC_CARS])
        for _, d in last:
            assert not d.entities and len(d.deletions) == 1
            (dl,) = d.deletions
            assert dl.type == dl.ALL and _ns(dl.timestamp) == end


@pytest.mark.parametrize("name", ["rule", "crash"])
def test_episode_metadata_and_summary(written, decoded, name):
    b, path, counts = written[name]
    starts, ends, _ = _episodes(b)
    info = W.read_mcap_summary(path)
    assert info["episode_ids"] == b.episode_id
    assert info["messages"] == counts["messages"] and info["chunks"] == b.num_episodes
    assert (info["start_ns"], info["end_ns"]) == (W.EPOCH_NS, int(ends[-1]))
    per_topic: dict[str, int] = {}
    for topic, *_ in decoded[name]:
        per_topic[topic] = per_topic.get(topic, 0) + 1
    assert info["topic_counts"] == per_topic
    assert per_topic[W.TOPIC_EPISODE] == b.num_episodes
    assert info["schemas"][W.TOPIC_CARS] == "foxglove.SceneUpdate"
    for e, meta in enumerate(info["episodes"]):
        assert meta["level"] == str(b.level) and meta["split"] == b.split
        assert (int(meta["start_ns"]), int(meta["end_ns"])) == (starts[e], ends[e])
        assert int(meta["map_seed"]) == b.map_seed[e]
        assert meta["outcome_0"] in ("goal", "collision", "offroad", "deadlock", "timeout")
    logs = [(m.log_time, d) for t, _, m, d in decoded[name] if t == W.TOPIC_EPISODE]
    assert [lt for lt, _ in logs] == starts.tolist()
    for (_, d), eid in zip(logs, b.episode_id, strict=True):
        assert eid in d.message


@pytest.mark.parametrize("name", ["rule", "crash"])
def test_container_indexes_and_crcs(written, name):
    """What Foxglove's indexed reader relies on: message indexes that point at every
    message, chunk indexes, summary offsets, and the summary CRC."""
    _, path, _ = written[name]
    raw = path.read_bytes()
    records = list(StreamReader(str(path), emit_chunks=True, validate_crcs=True).records)
    chunks = [(i, r) for i, r in enumerate(records) if isinstance(r, Chunk)]
    for i, chunk in chunks:
        stream, n = get_chunk_data_stream(chunk, validate_crc=True)
        data = stream.read(n)
        msgs, off = {}, 0
        while off < len(data):
            op, ln = struct.unpack_from("<BQ", data, off)
            if op == 0x05:
                msgs[off] = struct.unpack_from("<HIQ", data, off + 9)[::2]
            off += 9 + ln
        indexed = {}
        for r in records[i + 1 :]:
            if not isinstance(r, MessageIndex):
                break
            assert [t for t, _ in r.records] == sorted(t for t, _ in r.records)
            indexed.update({o: (r.channel_id, t) for t, o in r.records})
        assert indexed == msgs
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert len(summary.chunk_indexes) == len(chunks) == summary.statistics.chunk_count
    for ci, (_, chunk) in zip(summary.chunk_indexes, chunks, strict=True):
        assert raw[ci.chunk_start_offset] == 0x06
        assert ci.message_start_time == chunk.message_start_time
        for off in ci.message_index_offsets.values():
            assert raw[off] == 0x07
    # footer: summary CRC over the summary section and the footer's first fields
    footer = len(raw) - 8 - (1 + 8 + 20)
    summary_start, offsets_start, crc = struct.unpack_from("<QQI", raw, footer + 9)
    assert raw[footer] == 0x02 and raw[-8:] == raw[:8] == W.MAGIC
    assert zlib.crc32(raw[summary_start : footer + 9 + 16]) == crc
    op = struct.unpack_from("<B", raw, offsets_start)[0]
    assert op == 0x0E  # summary offsets follow the summary groups


def test_deterministic_bytes(batches, tmp_path):
    b = batches["rule"]
    digests = []
    for i in range(2):
        p = tmp_path / f"{i}" / "part.mcap"
        p.parent.mkdir()
        W.write_mcap(b, p)
        digests.append(hashlib.sha256(p.read_bytes()).hexdigest())
    assert digests[0] == digests[1]


@pytest.mark.parametrize("compression", ["lz4", ""])
def test_other_compressions(batches, tmp_path, compression):
    b = batches["crash"]
    p = tmp_path / "x.mcap"
    counts = W.write_mcap(b, p, compression=compression)
    msgs = _decoded(p)
    assert len(msgs) == counts["messages"]
    with open(p, "rb") as f:
        assert {c.compression for c in make_reader(f).get_summary().chunk_indexes} == {compression}


def test_atomic_write(batches, tmp_path, monkeypatch):
    b = batches["rule"]
    p = tmp_path / "part.mcap"
    W.write_mcap(b, p)
    assert [q.name for q in tmp_path.iterdir()] == ["part.mcap"]  # no temp file left
    before = p.read_bytes()

    calls = []
    real = W._write_chunk

    def failing(*args, **kw):
        calls.append(1)
        if len(calls) == 3:
            raise OSError("disk full")
        return real(*args, **kw)

    monkeypatch.setattr(W, "_write_chunk", failing)
    with pytest.raises(OSError, match="disk full"):
        W.write_mcap(b, p)
    assert p.read_bytes() == before  # the old file is untouched
    q = tmp_path / "new.mcap"
    calls.clear()
    with pytest.raises(OSError, match="disk full"):
        W.write_mcap(b, q)
    assert not q.exists()
    assert [r.name for r in tmp_path.iterdir()] == ["part.mcap"]


def test_car_label():
    assert W.car_label("pemn", np.float32(0.2)) == "pemn α=0.2"
    assert W.car_label("pemn", 1.0) == "pemn α=1"
    assert W.car_label("pemn", 0.0) == "pemn α=0"
    assert W.car_label("rule", math.nan) == "rule"


def test_start_time_labels_and_states(batches, tmp_path):
    """Shards start at 2026-01-01T00:00:00Z; each car entity carries its policy and alpha as
    a text label and as metadata; /state/car_<a> carries the steps' speed and commands."""
    import dataclasses

    b = batches["crash"]
    alpha = np.tile(np.array([0.2, np.nan], np.float32), (b.num_episodes, 1))
    b = dataclasses.replace(b, alpha=alpha, policy=["pemn", "ippo"])
    path = tmp_path / "labels.mcap"
    W.write_mcap(b, path)
    info = W.read_mcap_summary(path)
    utc = datetime.timezone.utc
    start = datetime.datetime.fromtimestamp(info["start_ns"] // 1_000_000_000, tz=utc)
    assert start == datetime.datetime(2026, 1, 1, tzinfo=utc)
    assert info["start_ns"] % 1_000_000_000 == 0
    assert int(info["episodes"][0]["start_ns"]) == W.EPOCH_NS
    s = b.steps
    labels, states = np.zeros_like(s["valid"]), np.zeros_like(s["valid"])
    for topic, _, msg, dec in _decoded(path):
        e, t = _locate(b, msg.log_time)
        if topic == W.TOPIC_CARS and t < b.num_steps[e]:
            for ent in dec.entities:
                a = int(ent.id.rsplit("_", 1)[1])
                (text,) = ent.texts
                assert text.text == ("pemn α=0.2" if a == 0 else "ippo")
                assert text.billboard and text.scale_invariant and text.font_size > 0
                p = text.pose.position
                assert (p.x, p.y) == (float(s["x"][e, t, a]), float(s["y"][e, t, a]))
                assert p.z > W.CAR_HEIGHT_M  # above the roof
                meta = {kv.key: kv.value for kv in ent.metadata}
                want = {"role": b.role[a], "policy": b.policy[a]}
                if a == 0:
                    want["alpha"] = "0.2"
                assert meta == want
                labels[e, t, a] = True
        elif topic.startswith("/state/"):
            a = int(topic.rsplit("_", 1)[1])
            assert s["valid"][e, t, a] and not states[e, t, a]
            assert _ns(dec.timestamp) == msg.log_time
            for f in W.CAR_STATE_FIELDS:
                assert getattr(dec, f) == float(s[f][e, t, a]), f
            states[e, t, a] = True
    assert np.array_equal(labels, s["valid"]) and np.array_equal(states, s["valid"])
    assert (s["speed"][s["valid"]] != 0).any()


def test_layout_reads_the_written_topics(written):
    """The shipped Foxglove layout: a 3D panel on the scene topics, a plot of the cars'
    speeds and a log panel, every topic and field one that the writer writes."""
    layout = json.loads(W.layout_path().read_text(encoding="utf-8"))
    _, path, _ = written["rule"]
    topics = set(W.read_mcap_summary(path)["topic_counts"])
    panels = layout["configById"]
    kinds = {pid.split("!")[0]: cfg for pid, cfg in panels.items()}
    assert set(kinds) == {"3D", "Plot", "RosOut"}
    scene = kinds["3D"]
    assert {t for t, c in scene["topics"].items() if c["visible"]} == {W.TOPIC_MAP, W.TOPIC_CARS}
    assert scene["followTf"] in {"map"} | {f"car_{a}" for a in range(2)}
    paths = [p["value"] for p in kinds["Plot"]["paths"]]
    assert paths == [f"{W.state_topic(a)}.speed" for a in range(2)]
    assert all(p.rsplit(".", 1)[0] in topics for p in paths)
    assert "speed" in W.CAR_STATE_FIELDS
    assert kinds["RosOut"]["topicToRender"] == W.TOPIC_EPISODE in topics

    def leaves(node):
        if isinstance(node, str):
            return [node]
        return leaves(node["first"]) + leaves(node["second"])

    assert sorted(leaves(layout["layout"])) == sorted(panels)
