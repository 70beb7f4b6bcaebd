"""The /guide record with its values in MCAP attachments (nodes/control/guide_track.py): the
packed float16 bytes natively and by numpy alike, a frame decoded from its attachment bit for
bit the float16 rounding of the fields and the base64 form's frame, the message valid against
its registered schema, the write-then-read round trip through a real file, and the failures:
a missing or corrupt attachment, a file cut short, a flipped byte."""
import jsonschema
import numpy as np
import pytest
import torch
import zstandard

from sphgraph.nodes.control import guide_track
from sphgraph.nodes.control.guide_block import Block
from sphgraph.nodes.control.guide_grid import GuideGrid
from sphgraph.nodes.control.guide_track import (ATTACHED, ATTACHMENT_MEDIA_TYPE, GUIDE_SCHEMA,
                                                guide_message, guide_record, pack_half,
                                                track_from_guide_messages)
from sphgraph.runtime.context import Context
from sphgraph.runtime.mcap_output import McapOutput, NullOutput
from sphgraph.runtime.mcap_read import recover_messages

SHAPE = (20, 9, 13)
GRID = GuideGrid((0.0, 0.0, 0.0), 0.0227, SHAPE, 0.0227, None)


def fields(seed, lo=(3, 0, 5), hi=(17, 6, 12)):
    """Fields zero outside [lo, hi), with float16's specials inside (a -0, a subnormal, the
    largest value, a rounding tie)."""
    g = torch.Generator().manual_seed(seed)
    f = torch.zeros(4, *SHAPE)
    box = (slice(None),) + tuple(slice(a, b) for a, b in zip(lo, hi))
    f[box] = torch.rand(4, *[b - a for a, b in zip(lo, hi)], generator=g) * 3.0 - 1.0
    f[(1, *lo)] = -0.0
    f[(2, lo[0] + 1, lo[1], lo[2])] = 6e-8
    f[(3, lo[0] + 2, lo[1], lo[2])] = 65504.0
    f[(0, lo[0] + 3, lo[1], lo[2])] = 1.0 + 2 ** -11
    return f


@pytest.mark.parametrize("count", [0, 1, 7, 10_001, 1_000_003])
def test_packed_float16_bytes_are_numpys_bit_for_bit(count, monkeypatch):
    """float16 rounding (by the CPU's conversion instruction where it has one) as numpy's:
    ties to even, subnormals, overflow to inf, -0; the largest case over a million float32
    bit patterns of every exponent float16 can round to (and beyond it), NaN left out."""
    g = torch.Generator().manual_seed(count)
    f = torch.randn(count, generator=g) * 100.0
    if count > 1000:
        bits = torch.randint(0x2F000000, 0x47FFFFFF, (count,), generator=g, dtype=torch.int64)
        sign = torch.randint(0, 2, (count,), generator=g, dtype=torch.int64) << 31
        f = (bits | sign).to(torch.int32).view(torch.float32)
        ties = torch.arange(1, 2048, dtype=torch.float32) * 2 ** -11 + 1.0 + 2 ** -12
        f[:ties.numel()] = ties                      # half-way between float16 neighbours
    if count > 5:
        f[:5] = torch.tensor([-0.0, 6e-8, 65504.0, 70000.0, 1.0 + 2 ** -11])
    native = pack_half(f)
    monkeypatch.setenv("SPHGRAPH_NATIVE", "0")
    with np.errstate(over="ignore"):           # 70000: float16's inf
        want = np.ascontiguousarray(f.numpy().astype("<f2").view(np.uint8).reshape(-1, 2).T)
    assert pack_half(f) == native == want.tobytes()
    assert torch.equal(guide_track.unpack_half(native, count).view(torch.int32),
                       f.half().float().view(torch.int32))


@pytest.mark.parametrize("count", [65536, 65533])
def test_every_float16_bit_pattern_unpacks_as_numpy_converts_it(count, monkeypatch):
    """The native unpacking (the CPU's conversion instruction, eight at a time, where it has
    one; the tail one by one) against numpy's float16 -> float32 over every bit pattern, in a
    shuffled order: the same float32 bits, infinities, subnormals and -0 included; a NaN stays
    a NaN with its sign (a signalling one comes out quieted, as c10::Half's scalar
    conversion quiets it)."""
    halves = torch.randperm(65536, generator=torch.Generator().manual_seed(count))[:count]
    bits = halves.numpy().astype("<u2")
    raw = np.ascontiguousarray(bits.view(np.uint8).reshape(-1, 2).T).tobytes()
    native = guide_track.unpack_half(raw, count).numpy().view("<u4")
    monkeypatch.setenv("SPHGRAPH_NATIVE", "0")
    assert np.array_equal(guide_track.unpack_half(raw, count).numpy().view("<u4"),
                          bits.view("<f2").astype("<f4").view("<u4"))
    want = bits.view("<f2").astype("<f4")
    nan = np.isnan(want)
    assert 0 < nan.sum() < count
    assert np.array_equal(native[~nan], want.view("<u4")[~nan])
    got = native.view("<f4")
    assert np.isnan(got[nan]).all() and np.array_equal(np.signbit(got[nan]), np.signbit(want[nan]))
    quiet = nan & ((bits & 0x0200) != 0)                 # quiet NaNs: their payload kept too
    assert np.array_equal(native[quiet], want.view("<u4")[quiet])


@pytest.mark.parametrize("native_on", [True, False])
def test_an_attached_frame_decodes_to_the_float16_fields_bit_for_bit(native_on, monkeypatch):
    """Its fields are the float16 rounding of what was recorded, everywhere (a -0 kept), and
    fields and d phi / dt are those of the same frame written as base64 text."""
    if not native_on:
        monkeypatch.setenv("SPHGRAPH_NATIVE", "0")
    f = fields(1)
    m, data = guide_record(0.01, 3, 0.045, GRID, Block(f), "/guide/0")
    assert m["encoding"] == ATTACHED and m["attachment"] == "/guide/0" and "phi" not in m
    assert m["box"] == [[3, 0, 5], [17, 6, 12]]
    got_f, got_r = track_from_guide_messages([(0.01, m)], {"/guide/0": data})._frame(0)
    old_f, old_r = track_from_guide_messages([(0.01, guide_message(0.01, 3, 0.045, GRID, f))]
                                             )._frame(0)
    rounded = f.half().float()
    assert torch.equal(got_f.view(torch.int32), rounded.view(torch.int32))
    assert torch.equal(got_f.view(torch.int32), old_f.view(torch.int32))
    assert torch.equal(got_r, old_r) and bool(got_r.abs().max() > 0)
    # compressed: a smooth field's packed values (a Gaussian blob, as the smoothed fields
    # are) take well under the 8 bytes a cell's four float16 do
    c = torch.stack(torch.meshgrid(*[torch.arange(n, dtype=torch.float32) for n in SHAPE],
                                   indexing="ij"))
    blob = torch.exp(-((c - torch.tensor([10.0, 3.0, 8.0]).view(3, 1, 1, 1)) ** 2).sum(0) / 8.0)
    smooth = torch.stack([blob, 0.3 * blob, -0.2 * blob, 0.1 * blob])
    smooth[smooth.abs() < 1e-4] = 0.0
    m, data = guide_record(0.01, 3, 0.045, GRID, Block(smooth), "/guide/0")
    (i0, j0, k0), (i1, j1, k1) = m["box"]
    assert len(data) < 0.7 * 8 * (i1 - i0) * (j1 - j0) * (k1 - k0)


def test_the_message_is_valid_against_its_registered_schema():
    m, _ = guide_record(0.0, 0, 0.045, GRID, Block(fields(2)), "/guide/0")
    jsonschema.validate(m, GUIDE_SCHEMA)
    jsonschema.validate(guide_message(0.0, 0, 0.045, GRID, fields(2)), GUIDE_SCHEMA)
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate({k: v for k, v in m.items() if k != "attachment"}, GUIDE_SCHEMA)


def test_a_missing_or_corrupt_attachment_is_a_clear_error():
    m, data = guide_record(0.0, 0, 0.045, GRID, Block(fields(3)), "/guide/0")
    with pytest.raises(ValueError, match="guide frame 0: its values, attachment '/guide/0', "
                                         "are not in the file"):
        track_from_guide_messages([(0.0, m)], {})
    for bad in (b"not zstd", zstandard.ZstdCompressor().compress(b"\0" * 10)):
        with pytest.raises(ValueError, match="guide frame 0 .*malformed"):
            track_from_guide_messages([(0.0, m)], {"/guide/0": bad})._frame(0)


def write_frames(out_dir, count):
    """A file with ``count`` guide frames written as the recorder writes them (each frame's
    attachment, then its message), one per chunk."""
    frames = [fields(10 + k) for k in range(count)]
    with McapOutput(out_dir, {}, chunk_size=1) as out:
        ch = out.channel("/guide", guide_track.GUIDE_SCHEMA_NAME, GUIDE_SCHEMA)
        for k, f in enumerate(frames):
            name = f"/guide/{k}"
            m, data = guide_record(0.01 * k, k, 0.045, GRID, Block(f), name)
            out.attachment(name, data, 0.01 * k, ATTACHMENT_MEDIA_TYPE)
            ch.write(0.01 * k, m)
            out.attachment(f"other/{k}", b"unrelated", 0.01 * k, "text/plain")
    return frames, out_dir / "run.mcap"


def read(path):
    ctx = Context(device=torch.device("cpu"), seed=0, output=NullOutput(), end_time=1.0)
    messages, attached, damage = ctx.read_log(str(path), ["/guide"], "/guide/")
    return track_from_guide_messages(messages["/guide"], attached), attached, damage


def test_frames_written_to_a_file_read_back_bit_for_bit(tmp_path):
    frames, path = write_frames(tmp_path / "r", 3)
    track, attached, damage = read(path)
    assert damage is None and sorted(attached) == ["/guide/0", "/guide/1", "/guide/2"]
    assert track.times == [0.0, 0.01, 0.02]
    for k, f in enumerate(frames):
        assert torch.equal(track.frame(k).view(torch.int32), f.half().float().view(torch.int32))


def test_a_preview_cut_short_keeps_its_whole_frames(tmp_path):
    """Cut inside the last attachment: the frames before it are read, and a message is never
    recovered without its values (they are written first)."""
    frames, path = write_frames(tmp_path / "r", 3)
    raw = path.read_bytes()
    last = raw.rfind(b"/guide/2")          # the index or the record: the record comes first
    cut = raw.find(b"/guide/2")
    assert 0 < cut < last
    path.write_bytes(raw[:cut + 100])
    track, attached, damage = read(path)
    assert damage is not None and "truncated" in damage
    assert "/guide/2" not in attached and len(track.times) == 2
    assert torch.equal(track.frame(1).view(torch.int32),
                       frames[1].half().float().view(torch.int32))


def test_a_flipped_byte_in_an_attachment_is_noticed(tmp_path):
    _, path = write_frames(tmp_path / "r", 2)
    raw = bytearray(path.read_bytes())
    at = raw.find(b"/guide/1") + 60          # inside the record's data
    raw[at] ^= 0xFF
    path.write_bytes(bytes(raw))
    rec = recover_messages(path, ["/guide"], attachments="/guide/")
    list(rec)
    assert "/guide/1" not in rec.attachments and "/guide/0" in rec.attachments
    assert any("attachment record: CRC mismatch" in why for _, why in rec.report.bad_chunks)
    with pytest.raises(ValueError, match="guide frame 1: its values"):
        read(path)


def test_a_flipped_byte_in_an_attachments_header_skips_that_record_only(tmp_path):
    """The record's length frames it: a damaged name or length field loses that attachment,
    not the records after it (the later frames' messages and attachments)."""
    _, path = write_frames(tmp_path / "r", 3)
    raw = bytearray(path.read_bytes())
    at = raw.find(b"/guide/1")
    raw[at + 2] ^= 0xFF                          # inside the name
    raw[at - 4] ^= 0x01                          # the name's length prefix
    path.write_bytes(bytes(raw))
    rec = recover_messages(path, ["/guide"], attachments="/guide/")
    assert len(list(rec)) == 3
    assert sorted(rec.attachments) == ["/guide/0", "/guide/2"]


def test_malformed_frames_are_value_errors():
    """A box empty along one axis holds no cells; an attachment name that is not a string
    and values of the wrong type are one-line errors, not tracebacks."""
    m, data = guide_record(0.0, 0, 0.045, GRID, Block(fields(5)), "/guide/0")
    thin = {**m, "box": [[5, 0, 0], [5, 9, 13]]}
    empty = track_from_guide_messages([(0.0, thin)], {"/guide/0": guide_record(
        0.0, 0, 0.045, GRID, Block(torch.zeros(4, *SHAPE)), "/guide/0")[1]}).block(0)
    assert empty.values.numel() == 0
    with pytest.raises(ValueError, match="guide frame 0: its values, attachment \\['x'\\]"):
        track_from_guide_messages([(0.0, {**m, "attachment": ["x"]})], {"/guide/0": data})
    old = guide_message(0.0, 0, 0.045, GRID, fields(5))
    with pytest.raises(ValueError, match="guide frame 0 .*malformed"):
        track_from_guide_messages([(0.0, {**old, "phi": 5})])._frame(0)


def test_a_blocks_record_is_the_whole_grids():
    """The recorder writes the HR fields' block (the cells the particles reach): its message
    and values are those of the same fields over the whole grid."""
    f = fields(4)
    inner = Block.crop(f, (2, 0, 3), (19, 8, 13))
    assert guide_record(0.0, 0, 0.045, GRID, inner, "/guide/0") == \
        guide_record(0.0, 0, 0.045, GRID, Block(f), "/guide/0")
    empty = guide_record(0.0, 0, 0.045, GRID, Block(torch.zeros(4, 2, 2, 2), (5, 5, 5)), "g")
    assert empty[0]["box"] == [[0, 0, 0], [0, 0, 0]]


def test_the_files_summary_counts_its_attachments(tmp_path, capsys):
    from sphgraph.runtime.cli import main
    from sphgraph.runtime.mcap_read import summary
    _, path = write_frames(tmp_path / "r", 2)
    att = summary(path)["attachments"]
    assert att["count"] == 4 and att["bytes"] > 2 * len(b"unrelated")
    raw = path.read_bytes()                  # cut: no summary section, the scan counts them
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(raw[:raw.find(b"/guide/1")])
    assert summary(cut)["attachments"]["count"] == 2
    assert main(["replay", str(path)]) == 0
    assert "attachments: 4 (" in capsys.readouterr().out
