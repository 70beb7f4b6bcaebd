"""The ``/guide`` record: the preview's occupancy and momentum fields over the match-point
region, for guided matching (docs/control.md), and the track the HR run reads back.

One message (schema ``sphgraph.control.Guide``, JSON, registered in the file) per guide frame::

    {"time": t, "step": n, "spacing": s_LR,
     "grid": {"lo": [x, y, z], "cell": c, "shape": [nx, ny, nz], "sigma": sigma,
              "walls": [[lo], [hi]] or null},
     "encoding": "float16-le-shuffled-zstd-attachment", "box": [[i0, j0, k0], [i1, j1, k1]],
     "attachment": "/guide/<recorder id>/<n>"}

The values, phi then the three components of M (Mx, then My, then Mz), each over ``box`` in C
order over (x, y, z) (definitions in :mod:`nodes.control.guide_grid`), are float16
little-endian, byte-shuffled (every value's low byte, then every high byte) and
zstd-compressed, in the MCAP attachment of that name (media type ``application/zstd``),
written just before the message: a file cut after a message holds its frame whole. Why not in
the message: as base64 text inside JSON (the earlier ``"encoding": "float16-le-base64"`` with
``"phi"`` and ``"momentum"`` strings, still read) the obstacle dam break's sixty frames were
78 MB of text, and reading them (the chunks' zstd, the JSON, the base64) took the guided run
0.19 s at set-up, a third of the guide's whole cost; attached, the same frames are 29 MB and
read in about 0.03 s (docs/control.md). ``box`` is the cells [i0, i1) x [j0, j1) x [k0, k1)
holding every cell whose float16 value is not +0 (``active_box``): the tank above the water
and ahead of the surge is zero, about half of an obstacle dam-break frame. A message without
``box`` (an earlier file) holds the whole grid.

Between two guide frames k-1 and k (times t0 < t <= t1, s = (t - t0) / (t1 - t0), h = t1 - t0)
the HR run takes phi by cubic Hermite interpolation in time, with the time derivative the
continuity equation gives exactly for these smoothed fields, d phi / dt = -div M:

    phi(t) = h00(s) phi0 + h10(s) h phi0' + h01(s) phi1 + h11(s) h phi1',   phi' = -div M

(h00 = 2s^3 - 3s^2 + 1, h10 = s^3 - 2s^2 + s, h01 = -2s^3 + 3s^2, h11 = s^3 - s^2), and M
linearly. Blending phi linearly would, for fluid that moves about a smoothing length between
frames, give two half-height images of a front instead of one front half way: an occupancy
error of the guide itself. Measured on the splash preview (frames every 10 ms against frames
recorded in between): the mean error of the blend is 0.0036 of the fluid's volume, of the
Hermite form 0.0016.
"""
from __future__ import annotations

import bisect
from dataclasses import dataclass, field

import numpy as np
import torch
import zstandard

from sphgraph.nodes.control.guide_block import Block, hull
from sphgraph.nodes.control.guide_grid import GuideGrid, decode, encode, native_kernels
from sphgraph.nodes.topics import GUIDE_TOPIC

GUIDE_SCHEMA_NAME = "sphgraph.control.Guide"
ENCODING = "float16-le-base64"                       # values in the message (earlier files)
ATTACHED = "float16-le-shuffled-zstd-attachment"     # values in an MCAP attachment
ATTACHMENT_MEDIA_TYPE = "application/zstd"
# zstd's fast level -3: on the obstacle preview's frames (0.81 MB of shuffled float16 each)
# 1.88x smaller, compressed in 0.86 ms and read back in 0.37 ms, against level 1's 2.02x,
# 1.58 and 0.67 ms and level 3's 2.07x, 3.0 and 0.98 ms (2-core AMD EPYC VM): the preview
# writes one frame every 10 ms of simulated time and the guided run reads each once
ZSTD_LEVEL = -3

_VEC3 = {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3}
GUIDE_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": GUIDE_SCHEMA_NAME,
    "description": "The preview's smoothed occupancy and momentum over the match-point region "
                   "(guided matching, docs/control.md)",
    "type": "object",
    "properties": {
        "time": {"type": "number", "description": "simulated time [s]"},
        "step": {"type": "integer", "description": "LR step index"},
        "spacing": {"type": "number", "description": "the preview's particle spacing [m]"},
        "grid": {
            "type": "object", "description": "cell-centred grid: cell (i, j, k) centred at "
            "lo + (i + 1/2, j + 1/2, k + 1/2) cell",
            "properties": {
                "lo": {**_VEC3, "description": "lower corner [m]"},
                "cell": {"type": "number", "description": "cell side [m]"},
                "shape": {"type": "array", "items": {"type": "integer", "minimum": 2},
                          "minItems": 3, "maxItems": 3, "description": "cells along x, y, z"},
                "sigma": {"type": "number", "description": "Gaussian smoothing (standard "
                          "deviation) of both fields [m]"},
                "walls": {"description": "the tank's inner box [[lo], [hi]]: particles' cubes "
                          "were kept inside it; null if unknown",
                          "oneOf": [{"type": "null"},
                                    {"type": "array", "items": _VEC3, "minItems": 2,
                                     "maxItems": 2}]},
            },
            "required": ["lo", "cell", "shape", "sigma"],
        },
        "encoding": {"type": "string", "enum": [ATTACHED, ENCODING],
                     "description": "float16 little-endian values, C order over (x, y, z): "
                                    "byte-shuffled and zstd-compressed in the attachment "
                                    "named by 'attachment' (phi, then Mx, My, Mz), or base64 "
                                    "in 'phi' and 'momentum'"},
        "attachment": {"type": "string", "description": "the MCAP attachment holding the "
                       "values (encoding " + ATTACHED + ")"},
        "box": {"type": "array", "minItems": 2, "maxItems": 2,
                "items": {"type": "array", "items": {"type": "integer", "minimum": 0},
                          "minItems": 3, "maxItems": 3},
                "description": "the cells [lo, hi) per axis the fields are stored over; every "
                               "other cell is zero (absent: the whole grid)"},
        "phi": {"type": "string", "description": "volume fraction of fluid per cell, smoothed"},
        "momentum": {"type": "string", "description": "momentum per volume [m/s]: the x, y "
                     "and z components, each over the box, one after the other"},
    },
    "required": ["time", "step", "spacing", "grid", "encoding"],
    "anyOf": [{"required": ["attachment"]}, {"required": ["phi", "momentum"]}],
}


def active_box(fields: torch.Tensor) -> tuple[list[int], list[int]]:
    """([i0, j0, k0], [i1, j1, k1]): the smallest box of cells holding every cell where some
    field (4, nx, ny, nz) is not +0 once rounded to float16 (bits, so that a -0 is kept and
    everything outside decodes to exactly what was encoded); ([0, 0, 0], [0, 0, 0]) if none."""
    bits = fields.detach().cpu().to(torch.float16).view(torch.int16)
    held = (bits != 0).any(0)
    lo, hi = [], []
    for axis in range(3):
        used = held.any(dim=[a for a in range(3) if a != axis]).nonzero()
        if used.numel() == 0:
            return [0, 0, 0], [0, 0, 0]
        lo.append(int(used[0]))
        hi.append(int(used[-1]) + 1)
    return lo, hi


def guide_record(time: float, step: int, spacing: float, grid: GuideGrid, fields: Block,
                 name: str) -> tuple[dict, bytes]:
    """(message, attachment data) of fields (a :class:`Block`, zero outside it; phi, then M)
    over their :func:`active_box`, the values in the attachment ``name`` (module
    docstring)."""
    ext = native_kernels()
    values = fields.values.detach().cpu().float()
    if ext is not None:        # the box and the packing in one pass (the same box and bytes)
        lo, hi, packed = ext.pack_active(values)
    else:
        lo, hi = active_box(values)              # in the block's own cells
        packed = pack_half(values[:, lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]])
    if hi != [0, 0, 0]:                          # the grid's cells
        lo = [a + s for a, s in zip(lo, fields.start)]
        hi = [b + s for b, s in zip(hi, fields.start)]
    message = {"time": time, "step": step, "spacing": spacing, "grid": grid.describe(),
               "encoding": ATTACHED, "box": [lo, hi], "attachment": name}
    # no zstd checksum: the MCAP attachment record's CRC covers these bytes, and the reader
    # checks it (a frame's checksum was a quarter of its zstd decoding: 0.26 against 0.19 ms)
    compressor = zstandard.ZstdCompressor(level=ZSTD_LEVEL)
    return message, compressor.compress(packed)


def guide_message(time: float, step: int, spacing: float, grid: GuideGrid,
                  fields: torch.Tensor) -> dict:
    """The record of fields with the values in the message, base64 (the earlier form, still
    read: module docstring)."""
    lo, hi = active_box(fields)
    block = fields[:, lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]
    return {"time": time, "step": step, "spacing": spacing, "grid": grid.describe(),
            "encoding": ENCODING, "box": [lo, hi], "phi": encode(block[0]),
            "momentum": encode(block[1:])}


def pack_half(f: torch.Tensor) -> bytes:
    """float16 little-endian values of f, byte-shuffled (module docstring): by the native
    kernel where it is built, else by numpy (the same bytes)."""
    f = f.detach().cpu().float().contiguous()
    ext = native_kernels()
    if ext is not None:
        return ext.pack_half(f)
    with np.errstate(over="ignore"):           # beyond float16: inf, as the native kernel
        pairs = f.numpy().astype("<f2").view(np.uint8).reshape(-1, 2)
    return np.ascontiguousarray(pairs.T).tobytes()


def unpack_half(raw: bytes, count: int) -> torch.Tensor:
    """The inverse of :func:`pack_half`: ``count`` float32 values (ValueError if the size
    differs); by the native kernel where it is built (the same values)."""
    if len(raw) != 2 * count:
        raise ValueError(f"a frame holds {len(raw) // 2} values, its box {count}")
    ext = native_kernels()
    if ext is not None:
        return ext.unpack_half(raw, count)
    pairs = np.frombuffer(raw, dtype=np.uint8).reshape(2, count)
    return torch.from_numpy(np.ascontiguousarray(pairs.T).view("<f2").astype(np.float32)
                            .reshape(-1))


def _box(m: dict, shape) -> list[int] | None:
    """The message's box as (i0, j0, k0, i1, j1, k1), None without one (ValueError if it is
    not inside the grid)."""
    if "box" not in m:
        return None
    lo, hi = m["box"]
    b = [int(v) for v in (*lo, *hi)]
    if len(b) != 6 or not all(0 <= b[a] <= b[a + 3] <= shape[a] for a in range(3)):
        raise ValueError(f"box {m['box']} is not inside the grid {list(shape)}")
    return b


@dataclass
class GuideTrack:
    """Every guide frame of a preview; fields decoded when first needed."""

    times: list[float]
    grid: GuideGrid
    spacing: float
    messages: list[dict]
    attachments: dict[str, bytes] = field(default_factory=dict, repr=False)
    _decoded: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def start(self) -> float:
        return self.times[0]

    @property
    def end(self) -> float:
        return self.times[-1]

    def frame(self, i: int) -> torch.Tensor:
        """Fields (4, nx, ny, nz) float32 of guide frame i, on the CPU (the last few decoded
        are kept: an update reads two neighbouring frames, the next one mostly the same)."""
        return self._frame(i)[0]

    def block(self, i: int) -> Block:
        """Guide frame i's fields over its stored box (zero elsewhere), float32 on the CPU:
        what an update at a frame's own time reads, with no whole grid made of it."""
        key = ("block", i)
        if key not in self._decoded:
            b = self._stored_box(i)
            size = [b[a + 3] - b[a] for a in range(3)]
            count = size[0] * size[1] * size[2]
            m = self.messages[i]
            try:
                if m["encoding"] == ATTACHED:
                    raw = zstandard.ZstdDecompressor().decompress(
                        self.attachments[m["attachment"]], max_output_size=8 * count,
                        allow_extra_data=False)
                    values = unpack_half(raw, 4 * count)
                else:
                    values = torch.cat([decode(m["phi"], count), decode(m["momentum"], 3 * count)])
            except (KeyError, TypeError, ValueError, AttributeError, zstandard.ZstdError) as e:
                raise self._malformed(i, e) from None
            self._keep(key, Block(values.reshape(4, *size), tuple(b[:3])))
        return self._decoded[key]

    def _frame(self, i: int) -> tuple[torch.Tensor, torch.Tensor]:
        """(fields, d phi / dt = -div M) of guide frame i over the whole grid, decoded and
        differentiated once (the Hermite form between frames needs both)."""
        if i not in self._decoded:
            blk, shape = self.block(i), self.grid.shape
            ext = native_kernels()
            if ext is not None:   # one native call: the whole grid and d phi / dt (bit for bit)
                entry = ext.frame_from_values(blk.values, list(shape), float(self.grid.cell),
                                              [*blk.start, *blk.stop])
            else:
                f = blk.whole(shape)
                entry = (f, -self.divergence(f[1:]))
            self._keep(i, entry)
        return self._decoded[i]

    def _stored_box(self, i: int) -> list[int]:
        """Frame i's box (i0, j0, k0, i1, j1, k1): as stored, the whole grid for a frame
        without one, no cells at all for one empty along some axis; ValueError naming the
        frame if it is not inside the grid."""
        shape = self.grid.shape
        try:
            b = _box(self.messages[i], shape) or [0, 0, 0, *shape]
        except (TypeError, ValueError) as e:
            raise self._malformed(i, e) from None
        return b if all(b[a] < b[a + 3] for a in range(3)) else [0, 0, 0, 0, 0, 0]

    def _malformed(self, i: int, e: Exception) -> ValueError:
        return ValueError(f"guide frame {i} (t = {self.times[i]:.6g} s): malformed ({e})")

    def _keep(self, key, entry) -> None:
        """Cache a decoded frame, the last few only."""
        if len(self._decoded) >= 4:
            self._decoded.pop(next(iter(self._decoded)))
        self._decoded[key] = entry

    def _span(self, t: float) -> tuple[int, float, list[int]]:
        """(k, alpha, the frames the fields at t are made of) as :meth:`at` takes them."""
        last = len(self.times) - 1
        k = bisect.bisect_left(self.times, t - 1e-9 * max(1.0, abs(t)))
        if k <= 0 or k > last:
            return min(max(k, 0), last), 0.0, [min(max(k, 0), last)]
        t0, t1 = self.times[k - 1], self.times[k]
        alpha = min(max((t1 - t) / (t1 - t0), 0.0), 1.0)
        if alpha == 0.0 or alpha == 1.0:
            return k, alpha, [k if alpha == 0.0 else k - 1]
        return k, alpha, [k - 1, k]

    def at(self, t: float, device) -> tuple[Block, int, float]:
        """(fields at t, k, alpha) for t_{k-1} < t <= t_k, alpha = (t_k - t) / (t_k - t_{k-1})
        as in blended matching, interpolated as in the module docstring; the first or last
        frame outside their span. The fields come over the cells outside which they are zero
        (:meth:`box_at`)."""
        k, alpha, frames = self._span(t)
        if len(frames) == 1:
            b = self.block(frames[0])
            return Block(b.values.to(device), b.start), k, alpha
        t0, t1 = self.times[k - 1], self.times[k]
        (f0, r0), (f1, r1) = self._frame(k - 1), self._frame(k)
        f0, f1, r0, r1 = f0.to(device), f1.to(device), r0.to(device), r1.to(device)
        s, h = 1.0 - alpha, t1 - t0
        h00, h10 = 2 * s ** 3 - 3 * s ** 2 + 1, s ** 3 - 2 * s ** 2 + s
        h01, h11 = -2 * s ** 3 + 3 * s ** 2, s ** 3 - s ** 2
        coefficients = [h00, h10, h01, h11, h, alpha, s]
        ext = native_kernels() if f0.device.type == "cpu" else None
        if ext is not None:     # one pass instead of ten tensor operations (bit for bit)
            f = ext.hermite(f0, r0, f1, r1, coefficients)
        else:
            f = hermite_torch(f0, r0, f1, r1, coefficients)
        return Block.crop(f, *self.box_at(t)), k, alpha

    def box_at(self, t: float) -> tuple[tuple[int, ...], tuple[int, ...]]:
        """(start, stop): the cells outside which the fields :meth:`at` gives for t are zero:
        a frame's stored box; between two frames both boxes and a cell around them (the
        Hermite form's d phi / dt = -div M reaches a cell beyond M)."""
        frames = self._span(t)[2]
        boxes = [self._stored_box(i) for i in frames]
        lo, hi = hull(*((tuple(b[:3]), tuple(b[3:])) for b in boxes))
        if len(frames) == 1:
            return lo, hi
        return (tuple(max(a - 1, 0) for a in lo),
                tuple(min(b + 1, n) for b, n in zip(hi, self.grid.shape)))

    def divergence(self, m: torch.Tensor) -> torch.Tensor:
        """div M (nx, ny, nz) by central differences (one-sided at the faces)."""
        return sum(torch.gradient(m[a], spacing=self.grid.cell, dim=a)[0] for a in range(3))


def hermite_torch(f0: torch.Tensor, r0: torch.Tensor, f1: torch.Tensor, r1: torch.Tensor,
                  c: list[float]) -> torch.Tensor:
    """The fields between frames 0 and 1 (module docstring), r the frames' d phi / dt and
    c = (h00, h10, h01, h11, h, alpha, s): the torch body of the native ``hermite``."""
    h00, h10, h01, h11, h, alpha, s = c
    phi = (h00 * f0[0] + h01 * f1[0] + h * (h10 * r0 + h11 * r1))
    momentum = alpha * f0[1:] + s * f1[1:]
    return torch.cat([phi.clamp_min(0.0).unsqueeze(0), momentum])


def track_from_guide_messages(messages: list[tuple[float, dict]],
                              attachments: dict[str, bytes] | None = None) -> GuideTrack:
    """A track from decoded ``/guide`` messages and the file's attachments their values are in
    (ValueError naming the first bad one)."""
    attachments = attachments or {}
    if not messages:
        raise ValueError(f"no guide frames (topic {GUIDE_TOPIC} is empty or missing: record the "
                         "preview with control.record's guide: true)")
    try:
        first = messages[0][1]
        grid = GuideGrid.from_description(first["grid"])
        spacing = float(first["spacing"])
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"guide frame 0: malformed ({e})") from None
    times, kept = [], []
    for n, (_, m) in enumerate(messages):
        if not isinstance(m, dict) or m.get("grid") != first["grid"]:
            raise ValueError(f"guide frame {n}: its grid differs from the first frame's")
        if m.get("encoding") not in (ATTACHED, ENCODING):
            raise ValueError(f"guide frame {n}: unknown encoding {m.get('encoding')!r}")
        name = m.get("attachment")
        if m["encoding"] == ATTACHED and not (isinstance(name, str) and name in attachments):
            raise ValueError(f"guide frame {n}: its values, attachment {name!r}, are not in "
                             "the file (or were damaged)")
        try:
            times.append(float(m["time"]))
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"guide frame {n}: malformed ({e})") from None
        kept.append(m)
    if any(b <= a for a, b in zip(times, times[1:])):
        raise ValueError("guide frame times are not increasing")
    return GuideTrack(times, grid, spacing, kept, attachments)
