"""McapOutput / NullOutput / mcap_read / nodes.schemas round trips.

Files written with ``runtime.mcap_output.McapOutput`` are read back twice: with the ``mcap``
package's own reader (independent of our code) and with ``runtime.mcap_read``.
"""
from __future__ import annotations

import base64
import csv
import json
import math

import numpy as np
import pytest
import torch
from mcap.reader import make_reader

from sphgraph.nodes.schemas import (
    FLOAT32,
    FLOAT64,
    POINTCLOUD_SCHEMA,
    SCENEUPDATE_SCHEMA,
    decode_pointcloud,
    pointcloud_message,
    scalar_series_schema,
    scene_update_spheres,
    time_to_foxglove,
)
from sphgraph.runtime.mcap_output import McapOutput, NullOutput
from sphgraph.runtime.mcap_read import McapReadError, read_messages, read_metadata, summary

FRONT_SCHEMA = scalar_series_schema("sphgraph.FrontPosition",
                                    {"time": "number", "x_front": "number"})
META = {
    "graph": json.dumps({"nodes": [{"id": "sim", "type": "WCSPH"}]}),
    "versions": "sphgraph 0.1.0; torch 2.x",
    "device": "cpu",
    "seed": "1234",
    "command": "sphgraph run graphs/dam_break.json --out runs/x",
}


def _cloud(rng: np.random.Generator, n: int) -> dict[str, np.ndarray]:
    pos = rng.standard_normal((n, 3)).astype(np.float32)
    speed = np.abs(rng.standard_normal(n)).astype(np.float32)
    return {"x": pos[:, 0], "y": pos[:, 1], "z": pos[:, 2], "speed": speed}


@pytest.fixture()
def written(tmp_path):
    """A run directory with 2 point-cloud topics (one schema), a metric channel, a table."""
    rng = np.random.default_rng(7)
    # Awkward but exact float32 values: denormal, -0.0, max, tiny, a value with no short decimal.
    special = np.array([1e-45, -0.0, 3.4028235e38, 1.1754944e-38, 0.1], dtype=np.float32)
    clouds, times = [], []
    out_dir = tmp_path / "run"
    with McapOutput(out_dir, META) as out:
        particles = out.channel("/particles", "foxglove.PointCloud", POINTCLOUD_SCHEMA)
        second = out.channel("/boundary", "foxglove.PointCloud", POINTCLOUD_SCHEMA)
        front = out.channel("/metrics/front", "sphgraph.FrontPosition", FRONT_SCHEMA)
        table = out.table("front.csv", ["time", "x_front"])
        for i in range(12):
            t = i / 30.0  # not exactly representable: exercises the ns rounding
            fields = _cloud(rng, 30_000)  # ~640 KB of base64 each -> several 1 MiB chunks
            fields["x"][: len(special)] = special
            # alternate numpy and torch inputs
            msg_fields = fields if i % 2 else {k: torch.from_numpy(v.copy())
                                               for k, v in fields.items()}
            particles.write(t, pointcloud_message(t, msg_fields))
            clouds.append(fields)
            times.append(t)
            x_front = float(fields["x"].max())
            front.write(t, {"time": t, "x_front": x_front})
            table.append([t, x_front])
        second.write(0.0, pointcloud_message(0.0, {"x": np.zeros(3), "y": np.ones(3)}))
    return {"dir": out_dir, "path": out_dir / "run.mcap", "clouds": clouds, "times": times}


def _bits(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype="<f4").view("<u4")


# --------------------------------------------------------------------------------------------
# Read back with the mcap package itself


def test_mcap_reader_sees_pointclouds(written):
    with open(written["path"], "rb") as f:
        reader = make_reader(f)
        header = reader.get_header()
        assert header.profile in ("", "sphgraph")
        summ = reader.get_summary()
        assert summ is not None and summ.statistics is not None
        # schema registered once, reused by both point-cloud topics
        names = sorted(s.name for s in summ.schemas.values())
        assert names == ["foxglove.PointCloud", "sphgraph.FrontPosition"]
        for s in summ.schemas.values():
            assert s.encoding == "jsonschema"
        pc_schema = next(s for s in summ.schemas.values() if s.name == "foxglove.PointCloud")
        assert json.loads(pc_schema.data) == POINTCLOUD_SCHEMA
        topics = {c.topic: c for c in summ.channels.values()}
        assert set(topics) == {"/particles", "/boundary", "/metrics/front"}
        assert all(c.message_encoding == "json" for c in topics.values())
        assert topics["/particles"].schema_id == topics["/boundary"].schema_id == pc_schema.id
        counts = summ.statistics.channel_message_counts
        assert counts[topics["/particles"].id] == 12
        assert counts[topics["/boundary"].id] == 1
        assert counts[topics["/metrics/front"].id] == 12
        # chunked, zstd, with message indexes
        assert len(summ.chunk_indexes) >= 2
        assert {c.compression for c in summ.chunk_indexes} == {"zstd"}
        assert all(c.message_index_offsets for c in summ.chunk_indexes)

        got = list(reader.iter_messages(topics=["/particles"]))
    assert len(got) == 12
    for k, (schema, channel, message) in enumerate(got):
        t = written["times"][k]
        assert schema.name == "foxglove.PointCloud"
        assert message.log_time == message.publish_time == round(t * 1e9)
        assert message.sequence == k
        msg = json.loads(message.data)
        assert msg["timestamp"] == time_to_foxglove(t)
        assert msg["frame_id"] == "world"
        assert msg["pose"] == {
            "position": {"x": 0.0, "y": 0.0, "z": 0.0},
            "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
        }
        assert msg["point_stride"] == 16
        assert msg["fields"] == [
            {"name": "x", "offset": 0, "type": 7},
            {"name": "y", "offset": 4, "type": 7},
            {"name": "z", "offset": 8, "type": 7},
            {"name": "speed", "offset": 12, "type": 7},
        ]
        # decode independently of nodes.schemas.decode_pointcloud
        raw = np.frombuffer(base64.b64decode(msg["data"]), dtype="<f4").reshape(-1, 4)
        ref = written["clouds"][k]
        for col, name in enumerate(["x", "y", "z", "speed"]):
            np.testing.assert_array_equal(_bits(raw[:, col]), _bits(ref[name]))


def test_mcap_reader_metadata_and_metrics(written):
    with open(written["path"], "rb") as f:
        reader = make_reader(f)
        metas = list(reader.iter_metadata())
        assert [m.name for m in metas] == ["sphgraph"]
        assert metas[0].metadata == META
        fronts = [json.loads(m.data) for _, _, m in reader.iter_messages(topics=["/metrics/front"])]
    assert [m["time"] for m in fronts] == written["times"]
    assert [m["x_front"] for m in fronts] == [float(c["x"].max()) for c in written["clouds"]]


# --------------------------------------------------------------------------------------------
# Read back with runtime.mcap_read


def test_mcap_read_messages(written):
    rows = list(read_messages(written["path"]))
    assert len(rows) == 25
    assert [r[1] for r in rows] == sorted(r[1] for r in rows)  # log-time order
    pcs = [(t, m) for topic, t, m in rows if topic == "/particles"]
    assert [t for t, _ in pcs] == [round(t * 1e9) / 1e9 for t in written["times"]]
    for (t, msg), ref in zip(pcs, written["clouds"]):
        dec = decode_pointcloud(msg)
        assert list(dec) == ["x", "y", "z", "speed"]
        for name, arr in dec.items():
            assert arr.dtype == np.float32
            np.testing.assert_array_equal(_bits(arr), _bits(ref[name]))
    only = list(read_messages(written["path"], topics="/boundary"))
    assert len(only) == 1 and only[0][0] == "/boundary" and only[0][1] == 0.0
    dec = decode_pointcloud(only[0][2])
    np.testing.assert_array_equal(dec["y"], np.ones(3, dtype=np.float32))
    both = list(read_messages(written["path"], topics=["/boundary", "/metrics/front"]))
    assert {r[0] for r in both} == {"/boundary", "/metrics/front"} and len(both) == 13


def test_mcap_read_summary_and_metadata(written):
    s = summary(written["path"])
    assert s["topics"] == {
        "/particles": {"schema": "foxglove.PointCloud", "schema_encoding": "jsonschema",
                       "message_encoding": "json", "count": 12},
        "/boundary": {"schema": "foxglove.PointCloud", "schema_encoding": "jsonschema",
                      "message_encoding": "json", "count": 1},
        "/metrics/front": {"schema": "sphgraph.FrontPosition", "schema_encoding": "jsonschema",
                           "message_encoding": "json", "count": 12},
    }
    assert s["message_count"] == 25
    assert s["start_time"] == 0.0
    assert s["end_time"] == round(11 / 30.0 * 1e9) / 1e9
    assert s["chunk_count"] >= 2
    assert s["metadata"] == ["sphgraph"]
    assert read_metadata(written["path"]) == {"sphgraph": META}


def test_csv_round_trip(written):
    with open(written["dir"] / "front.csv", newline="") as f:
        rows = list(csv.reader(f))
    assert rows[0] == ["time", "x_front"]
    assert [float(r[0]) for r in rows[1:]] == written["times"]
    assert [float(r[1]) for r in rows[1:]] == [float(c["x"].max()) for c in written["clouds"]]


def test_csv_rows_survive_without_close(tmp_path):
    out = McapOutput(tmp_path, {})
    table = out.table("sub/metrics.csv", ["a", "b"])
    table.append([1, 2.5])
    table.append([np.float32(0.1), torch.tensor(3.0)])
    with open(tmp_path / "sub" / "metrics.csv", newline="") as f:  # before close()
        rows = list(csv.reader(f))
    assert rows == [["a", "b"], ["1", "2.5"], [repr(float(np.float32(0.1))), "3.0"]]
    with pytest.raises(ValueError):
        table.append([1.0])
    with pytest.raises(ValueError):
        out.table("sub/metrics.csv", ["a"])
    for bad in ("../escape.csv", "/abs.csv", "run.mcap"):
        with pytest.raises(ValueError):
            out.table(bad, ["a"])
    out.close()


# --------------------------------------------------------------------------------------------
# McapOutput behaviour


def test_close_idempotent_and_writes_after_close_fail(tmp_path):
    out = McapOutput(tmp_path / "r", {"k": "v"})
    ch = out.channel("/m", "m", scalar_series_schema("m", {"v": "number"}))
    ch.write(0.5, {"v": 1.0})
    out.close()
    out.close()
    assert out.closed
    with pytest.raises(RuntimeError):
        ch.write(1.0, {"v": 2.0})
    with pytest.raises(RuntimeError):
        out.channel("/n", "m", {})
    assert summary(tmp_path / "r" / "run.mcap")["topics"]["/m"]["count"] == 1


def test_channel_registration_rules(tmp_path):
    with McapOutput(tmp_path, {}) as out:
        a = out.channel("/a", "foxglove.PointCloud", POINTCLOUD_SCHEMA)
        assert out.channel("/a", "foxglove.PointCloud", POINTCLOUD_SCHEMA) is a
        with pytest.raises(ValueError):
            out.channel("/a", "other", {"type": "object"})
        with pytest.raises(ValueError):  # same name, different schema
            out.channel("/b", "foxglove.PointCloud", {"type": "object"})
        out.channel("/c", "foxglove.SceneUpdate", SCENEUPDATE_SCHEMA).write(
            0.25, scene_update_spheres(0.25, "match_points", np.array([[0.0, 1.0, 2.0]]), 0.05)
        )
    with open(tmp_path / "run.mcap", "rb") as f:
        summ = make_reader(f).get_summary()
        assert sorted(s.name for s in summ.schemas.values()) == ["foxglove.PointCloud",
                                                                 "foxglove.SceneUpdate"]
    (_, t, msg), = read_messages(tmp_path / "run.mcap", "/c")
    assert t == 0.25
    sphere = msg["entities"][0]["spheres"][0]
    assert sphere["pose"]["position"] == {"x": 0.0, "y": 1.0, "z": 2.0}
    assert sphere["size"] == {"x": 0.05, "y": 0.05, "z": 0.05}
    assert set(msg["entities"][0]) == set(
        SCENEUPDATE_SCHEMA["properties"]["entities"]["items"]["required"]
    )


def test_message_values_are_json_friendly(tmp_path):
    with McapOutput(tmp_path, {}) as out:
        ch = out.channel("/m", "m", {"type": "object"})
        ch.write(0.0, {"np": np.float32(1.5), "arr": np.arange(3), "t": torch.tensor([1.0, 2.0]),
                       "nan": float("nan"), "inf": [math.inf]})
        with pytest.raises(ValueError):
            ch.write(-1.0, {})
        with pytest.raises(ValueError):
            ch.write(float("nan"), {})
    (_, _, msg), = read_messages(tmp_path / "run.mcap")
    assert msg == {"np": 1.5, "arr": [0, 1, 2], "t": [1.0, 2.0], "nan": None, "inf": [None]}


def test_json_encoding_reads_back_every_float_and_refuses_what_it_refused():
    """The messages' JSON (orjson): floats read back exactly (float32 values widened, tiny and
    huge ones), integers beyond 64 bits through the fallback, and objects that are no JSON
    value (a dataclass, a datetime, a plain object) a TypeError, as with the standard library."""
    import dataclasses
    import datetime
    import json
    from sphgraph.runtime.mcap_output import encode_json
    values = torch.randn(500, dtype=torch.float64) * 10.0 ** torch.randint(-30, 30, (500,))
    floats = values.tolist() + torch.randn(50).tolist() + [5e-324, 1.7976931348623157e308, -0.0]
    msg = {"f": floats, "big": 2 ** 70, "k": {3: "x"}}
    back = json.loads(encode_json(msg))
    assert back["f"] == floats and back["big"] == 2 ** 70 and back["k"] == {"3": "x"}
    assert math.copysign(1.0, back["f"][-1]) == -1.0

    @dataclasses.dataclass
    class State:
        x: int

    for bad in (State(1), datetime.datetime(2026, 12, 24), object()):
        with pytest.raises(TypeError, match="not JSON serialisable"):
            encode_json({"v": bad})


def test_tensors_and_arrays_are_written_as_their_lists():
    """Tensors and arrays in a message (a keyframe's points and samples) are written from
    their buffers: the same bytes as their ``tolist``, float32 values widened exactly (not
    their shortest float32 form), NaN and Inf as null, views and empty arrays alike."""
    import json
    from sphgraph.runtime.mcap_output import encode_json
    g = torch.Generator().manual_seed(3)
    f32 = torch.randn(400, 3, generator=g) * 10.0 ** torch.randint(-8, 8, (400, 1), generator=g)
    f32[5, 1], f32[7, 2] = float("nan"), float("inf")
    values = {"f32": f32, "f64": f32.double() / 3.0, "f16": f32[:20].half(),
              "b": f32[:, 0] > 0, "i": torch.arange(-5, 5), "u8": torch.arange(4).byte(),
              "view": f32[::3, 1:], "t": f32.t(), "empty": torch.zeros(0, 3),
              "scalar": torch.tensor(2.5), "np32": f32.numpy()[:4], "npf": np.float64(0.1),
              "big_endian": np.arange(6, dtype=">i4"), "big_endian_f": np.ones(3, dtype=">f8"),
              "masked": np.ma.masked_array([1.0, 2.0, 3.0], mask=[False, True, False])}
    as_lists = {k: (v.tolist() if hasattr(v, "tolist") else v) for k, v in values.items()}
    assert encode_json(values) == encode_json(as_lists)
    back = json.loads(encode_json(values))
    assert back["f32"][0] == [float(x) for x in f32[0]]       # widened float32 values
    assert back["f32"][5][1] is None and back["f32"][7][2] is None


def test_metadata_must_be_strings(tmp_path):
    with pytest.raises(TypeError):
        McapOutput(tmp_path, {"seed": 3})


def test_empty_run_is_valid(tmp_path):
    McapOutput(tmp_path, {"a": "b"}).close()
    s = summary(tmp_path / "run.mcap")
    assert s["topics"] == {} and s["message_count"] == 0 and s["start_time"] is None
    assert read_metadata(tmp_path / "run.mcap") == {"sphgraph": {"a": "b"}}
    assert list(read_messages(tmp_path / "run.mcap")) == []


# --------------------------------------------------------------------------------------------
# NullOutput and read errors


def test_null_output_accepts_everything():
    out = NullOutput()
    ch = out.channel("/particles", "foxglove.PointCloud", POINTCLOUD_SCHEMA)
    ch.write(0.0, pointcloud_message(0.0, {"x": np.zeros(2), "y": np.zeros(2)}))
    ch.write(-5.0, {"anything": object()})
    out.table("front.csv", ["time"]).append([1.0, 2.0, 3.0])
    out.add_metadata("x", {})
    with out:
        pass
    out.close()


def test_read_missing_file(tmp_path):
    missing = tmp_path / "nope.mcap"
    for fn in (read_messages, read_metadata, summary):
        with pytest.raises(McapReadError, match="no such file"):
            fn(missing)
    with pytest.raises(McapReadError, match="directory"):
        summary(tmp_path)


def test_read_not_mcap(tmp_path):
    bogus = tmp_path / "bogus.mcap"
    bogus.write_text("definitely not an mcap file, just some text\n" * 10)
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    for path in (bogus, empty):
        for fn in (read_messages, read_metadata, summary):
            with pytest.raises(McapReadError, match="not an MCAP file"):
                fn(path)
    assert issubclass(McapReadError, ValueError)


# --------------------------------------------------------------------------------------------
# nodes.schemas


def test_pointcloud_schema_matches_foxglove_layout():
    s = POINTCLOUD_SCHEMA
    assert s["title"] == "foxglove.PointCloud"
    assert s["required"] == ["timestamp", "frame_id", "pose", "point_stride", "fields", "data"]
    assert set(s["properties"]["timestamp"]["properties"]) == {"sec", "nsec"}
    pose = s["properties"]["pose"]["properties"]
    assert set(pose["position"]["properties"]) == {"x", "y", "z"}
    assert set(pose["orientation"]["properties"]) == {"x", "y", "z", "w"}
    assert s["properties"]["data"] == {
        "type": "string", "contentEncoding": "base64",
        "description": "Point data, interpreted using `fields`",
    }
    numeric = s["properties"]["fields"]["items"]["properties"]["type"]
    assert numeric["title"] == "foxglove.NumericType"
    assert {o["title"]: o["const"] for o in numeric["oneOf"]} == {
        "UNKNOWN": 0, "UINT8": 1, "INT8": 2, "UINT16": 3, "INT16": 4,
        "UINT32": 5, "INT32": 6, "FLOAT32": 7, "FLOAT64": 8,
    }
    assert FLOAT32 == 7 and FLOAT64 == 8
    sphere = SCENEUPDATE_SCHEMA["properties"]["entities"]["items"]["properties"]["spheres"]["items"]
    assert sphere["title"] == "foxglove.SpherePrimitive"
    assert sphere["required"] == ["pose", "size", "color"]


def test_pointcloud_message_validation_and_decode_float64():
    with pytest.raises(ValueError):
        pointcloud_message(0.0, {"x": np.zeros(3), "y": np.zeros(4)})
    with pytest.raises(ValueError):
        pointcloud_message(0.0, {"x": np.zeros((3, 1))})
    with pytest.raises(ValueError):
        pointcloud_message(0.0, {})
    empty = pointcloud_message(1.0, {"x": np.zeros(0), "y": np.zeros(0)})
    assert empty["data"] == "" and decode_pointcloud(empty)["x"].shape == (0,)
    # a FLOAT64 + FLOAT32 mixed layout with padding, as another writer might produce
    xs = np.array([1.0 / 3.0, -2.5, 1e300])
    ys = np.array([0.5, 0.25, -0.125], dtype=np.float32)
    buf = bytearray(16 * 3)
    for i in range(3):
        buf[16 * i: 16 * i + 8] = xs[i:i + 1].astype("<f8").tobytes()
        buf[16 * i + 8: 16 * i + 12] = ys[i:i + 1].astype("<f4").tobytes()
    msg = {"point_stride": 16, "data": base64.b64encode(bytes(buf)).decode(),
           "fields": [{"name": "x", "offset": 0, "type": FLOAT64},
                      {"name": "y", "offset": 8, "type": FLOAT32}]}
    dec = decode_pointcloud(msg)
    assert dec["x"].dtype == np.float64 and dec["x"].tolist() == xs.tolist()
    assert dec["y"].dtype == np.float32 and dec["y"].tolist() == ys.tolist()
    bad = dict(msg, fields=[{"name": "x", "offset": 12, "type": FLOAT64}])
    with pytest.raises(ValueError):
        decode_pointcloud(bad)


def test_time_conversion():
    assert time_to_foxglove(1.5) == {"sec": 1, "nsec": 500_000_000}
    assert time_to_foxglove(2.9999999999) == {"sec": 3, "nsec": 0}
    with pytest.raises(ValueError):
        time_to_foxglove(-0.1)


def test_scalar_series_schema():
    assert FRONT_SCHEMA == {
        "title": "sphgraph.FrontPosition",
        "type": "object",
        "properties": {"time": {"type": "number"}, "x_front": {"type": "number"}},
        "required": ["time", "x_front"],
    }
    with pytest.raises(ValueError):
        scalar_series_schema("bad", {"a": "float"})


# --------------------------------------------------------------------------------------------
# Writer: chunk size, streaming, flush interval, interrupts


def test_chunks_reach_the_disk_while_writing(tmp_path):
    """Streamed: with 64 KiB chunks, before close() the file on disk already holds every chunk
    but the one in progress, and the mcap package's own stream reader parses it."""
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader

    rng = np.random.default_rng(1)
    out = McapOutput(tmp_path, META, chunk_size=64 * 1024, flush_interval=0)
    ch = out.channel("/particles", "foxglove.PointCloud", POINTCLOUD_SCHEMA)
    raw_total = 0
    for i in range(30):
        data = pointcloud_message(i / 30, _cloud(rng, 2000))  # ~43 KB of JSON each
        ch.write(i / 30, data)
        raw_total += len(json.dumps(data))
    on_disk = (tmp_path / "run.mcap").read_bytes()
    chunks = []
    try:
        for rec in StreamReader(__import__("io").BytesIO(on_disk), emit_chunks=True).records:
            if isinstance(rec, Chunk):
                chunks.append(rec)
    except Exception:
        pass  # no footer yet: the reader runs off the end
    in_chunks = sum(c.uncompressed_size for c in chunks)
    assert len(chunks) >= 10
    assert in_chunks >= raw_total - 2 * 64 * 1024   # at most the chunk in progress is held
    out.close()
    with open(tmp_path / "run.mcap", "rb") as f:
        summ = make_reader(f).get_summary()
    assert summ.statistics.message_count == 30
    assert max(c.uncompressed_size for c in summ.chunk_indexes) < 64 * 1024 + 50_000


def test_flush_interval_closes_chunks_by_wall_time(tmp_path):
    now = [0.0]
    out = McapOutput(tmp_path, {}, flush_interval=2.0, clock=lambda: now[0])
    ch = out.channel("/m", "m", FRONT_SCHEMA)
    for i in range(10):           # 10 messages, 1 "second" apart
        now[0] += 1.0
        ch.write(i * 0.1, {"time": i * 0.1, "x_front": float(i)})
    out.close()
    with open(tmp_path / "run.mcap", "rb") as f:
        summ = make_reader(f).get_summary()
    # a chunk every 2 s of wall time: messages 2, 4, 6, 8, 10 close one each
    assert summ.statistics.chunk_count == 5
    assert [m["x_front"] for _, _, m in read_messages(tmp_path / "run.mcap")] == list(range(10))
    with pytest.raises(ValueError):
        McapOutput(tmp_path / "b", {}, chunk_size=0)
    with pytest.raises(ValueError):
        McapOutput(tmp_path / "c", {}, flush_interval=-1)


def test_sigint_during_a_write_is_held_until_the_record_is_whole(tmp_path, monkeypatch):
    """A Ctrl-C that lands inside the writer's add_message is delivered after it: the message
    is complete, KeyboardInterrupt follows, and close() finishes a valid file."""
    import os
    import signal

    from mcap.writer import Writer

    real = Writer.add_message
    fired = []

    def add_message_with_interrupt(self, *a, **kw):
        if not fired:
            fired.append(1)
            os.kill(os.getpid(), signal.SIGINT)   # handled while we are still inside
        return real(self, *a, **kw)

    monkeypatch.setattr(Writer, "add_message", add_message_with_interrupt)
    # Python's own Ctrl-C handler, as in a terminal (a suite started in the background by a
    # non-interactive shell inherits SIGINT ignored)
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        out = McapOutput(tmp_path, {})
        ch = out.channel("/m", "m", FRONT_SCHEMA)
        with pytest.raises(KeyboardInterrupt):
            try:
                ch.write(0.0, {"time": 0.0, "x_front": 1.0})
            finally:
                out.close()
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    finally:
        signal.signal(signal.SIGINT, previous)
    (_, t, msg), = read_messages(tmp_path / "run.mcap")
    assert msg == {"time": 0.0, "x_front": 1.0}
    assert summary(tmp_path / "run.mcap")["complete"] is True


def test_exception_while_logging_still_finishes_the_file(tmp_path):
    with pytest.raises(RuntimeError):
        with McapOutput(tmp_path, META) as out:
            ch = out.channel("/m", "m", FRONT_SCHEMA)
            ch.write(0.5, {"time": 0.5, "x_front": 2.0})
            raise RuntimeError("a node failed")
    with open(tmp_path / "run.mcap", "rb") as f:
        reader = make_reader(f)
        assert reader.get_summary().statistics.message_count == 1
        assert [m.metadata for m in reader.iter_metadata()] == [META]
