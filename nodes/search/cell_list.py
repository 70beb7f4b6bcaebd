"""Cell-list fixed-radius search in pure torch (CPU and CUDA): the default backend.

Layout. The axis with the largest extent is the *major* axis, the other two are *minor*. Space is
cut into cells ``c = r'/2`` wide along both minor axes and ``cx = r'/8`` long along the major axis
(``r'`` is the radius plus a few ulps, see ``_padded_radius``); a row of cells along the major
axis is a *column*. Sources are counting-sorted by the linear cell key
``(column_z * NY + column_y) * NX + cell_x`` (sort by key, then ``bincount`` + ``cumsum`` give the
cell start offsets), so a column is one contiguous run of the sorted array, its cells in order.

Scan. A query looks at the 5 x 5 columns around its own: the 27 cells of the classic cell list
with cells of size r, each split in two along the minor axes and finely along the major one. A
column at least r' away (in the minor plane) is skipped; in a kept column at minor-plane distance
g, only cells within ``w = sqrt(r'^2 - g^2)`` of the query along the major axis can hold a
neighbour, and they are one contiguous range ``[start[first], start[last + 1])`` of the sorted
array: one *entry* (query, range). The widths come from a small table over the query's position
inside its column (quantised conservatively). The candidates scanned fill about 2x the volume of
the search sphere (the plain 27-cell scan: 6.4x). A self search scans a half shell: the columns
after the query's own in offset order, and in its own column only the sorted indices after it;
so every unordered pair is tested once, i == j never, and the mirror pairs are added at the end.
Candidate pairs are generated from the entries with cumsum/arange (no Python loop over
particles), filtered by the exact test ``((q_i - s_j) ** 2).sum(-1) < r ** 2`` in the input
dtype, mapped back to input indices and sorted by (i, j).

Exactness. Cell coordinates are float64 ``floor(x / cell)`` (no subtraction of the minimum, so no
cancellation), and every bound used by the scan is conservative, with ``r'`` a little above r:
the scanned set is a superset of the pairs and the exact test decides. Cells only prune.

Memory. Queries go in blocks of ``query_block`` and candidate pairs in chunks of at most
``2 * candidate_chunk`` (8M by default), so a million particles need about 1.5 GB including the
35M-pair output. The dense start table is limited to ``4 * (N + M) + 2**20`` entries; a bounding
box too large for it (sparse scenes, huge coordinate ranges) switches to compacted cells: per-axis
ranks of the column coordinates with capped gaps and ranks of the major-axis cells, looked up with
``searchsorted`` (same pairs, somewhat slower). Nothing is allocated per cell of the bounding box
beyond that limit, so coordinates may span any finite range.

There is no ``max_neighbors`` here: a cell list never truncates.
"""
from __future__ import annotations

import math

import torch

from nodes.search import _check_inputs, _empty_pairs

COLUMN_DIVISIONS = 2          # columns are r'/2 wide: a query scans (2*2+1)^2 = 25 columns
ROW_DIVISIONS = 8             # cells are r'/8 long along the major axis
CANDIDATE_CHUNK = 1 << 22     # candidates per chunk: at most 2x this (8M) exist at once
QUERY_BLOCK = 1 << 16         # queries whose column entries are built at once
_QUANT = 32                   # positions inside a column are binned 32 x 32 for the width table
_SLACK = 0.125                # cells added to each end of a range (float32 rounding: < 1/16)


def _padded_radius(r: float, dtype: torch.dtype, max_abs: float) -> float:
    """Radius that decides which cells to scan: above r by more than any rounding can move a pair.

    A pair accepted by the float test has a true distance below r * (1 + a few eps of the input
    dtype); float64 cell coordinates are off by a few eps64 * |x|.
    """
    eps = torch.finfo(dtype).eps
    return r * (1.0 + 64.0 * eps) + 64.0 * 2.0 ** -52 * (max_abs + r)


def radius_pairs_cell_list(query: torch.Tensor, source: torch.Tensor | None, radius: float, *,
                           sparse: bool | None = None,
                           column_divisions: int = COLUMN_DIVISIONS,
                           row_divisions: int = ROW_DIVISIONS,
                           candidate_chunk: int = CANDIDATE_CHUNK,
                           query_block: int = QUERY_BLOCK) -> tuple[torch.Tensor, torch.Tensor]:
    """Exact fixed-radius pairs by cell list; same contract as ``nodes.search.radius_pairs``.

    ``sparse`` forces (True) or forbids (False) the compacted-cell lookup; None uses it only when
    the dense start table would be too large. The other keywords are tuning knobs (the tests use
    them to exercise every path); every setting returns the same pairs.
    """
    r = _check_inputs(query, source, radius)
    self_search = source is None
    src = query if self_search else source
    n, m = int(query.shape[0]), int(src.shape[0])
    dev = query.device
    if n == 0 or m == 0:
        return _empty_pairs(dev)
    K, rd = int(column_divisions), int(row_divisions)
    if K < 1 or rd < 1 or candidate_chunk < 1 or query_block < 1:
        raise ValueError("cell list: column_divisions, row_divisions, candidate_chunk and "
                         "query_block must be >= 1")

    q64 = query.double()
    s64 = q64 if self_search else src.double()
    lo = q64.min(0).values if self_search else torch.minimum(q64.min(0).values, s64.min(0).values)
    hi = q64.max(0).values if self_search else torch.maximum(q64.max(0).values, s64.max(0).values)
    lo_l, hi_l = lo.tolist(), hi.tolist()
    max_abs = max(abs(v) for v in lo_l + hi_l)
    rp = _padded_radius(r, query.dtype, max_abs)
    if not math.isfinite(max_abs / (rp / max(K, rd))) or not math.isfinite(rp * rp):
        raise ValueError(f"neighbour search: radius {r!r} is too small for coordinates as large "
                         f"as {max_abs:g}")

    grid = _Grid(lo_l, hi_l, K, rd, rp, n + m, sparse)
    s_key = grid.source_keys(s64, None if self_search else q64)
    s_order = torch.sort(s_key, stable=True).indices
    grid.build_table(s_key.index_select(0, s_order))
    ss = src.index_select(0, s_order)
    if self_search:
        q_order, qs, q64s = s_order, ss, s64.index_select(0, s_order)
    else:                                     # queries in cell order too: coherent memory access
        q_order = torch.sort(grid.query_sort_keys(q64), stable=True).indices
        qs = query.index_select(0, q_order)
        q64s = q64.index_select(0, q_order)
    # one contiguous 1-D tensor per axis: three 1-D gathers are much cheaper than one (T, 3)
    q_axes = [qs[:, k].contiguous() for k in range(3)]
    s_axes = q_axes if self_search else [ss[:, k].contiguous() for k in range(3)]

    r2 = r * r
    idx_dtype = torch.int32 if max(n, m) < 2**31 - 1 else torch.int64   # halves memory traffic
    out_a, out_b = [], []
    for q0 in range(0, n, query_block):
        if self_search:
            # half shell: each unordered pair once, from the query whose scan sees the other in a
            # forward column (offset after its own) or later in its own column's sorted run
            st, cnt = grid.entries(q64s[q0:q0 + query_block], first_col=grid.center)
            _after_self(st, cnt, q0)
        else:
            st, cnt = grid.entries(q64s[q0:q0 + query_block])        # (B, P) each
        qa = torch.arange(q0, q0 + st.shape[0], device=dev, dtype=idx_dtype).repeat_interleave(st.shape[1])
        for a_c, b_c in _candidate_chunks(qa, st.reshape(-1), cnt.reshape(-1), candidate_chunk, idx_dtype):
            hit = torch.nonzero(_squared_distance(q_axes, s_axes, a_c, b_c) < r2).squeeze(1)
            out_a.append(a_c.index_select(0, hit))
            out_b.append(b_c.index_select(0, hit))
    if not out_a:
        return _empty_pairs(dev)
    i = q_order.index_select(0, torch.cat(out_a))
    del out_a
    j = s_order.index_select(0, torch.cat(out_b))
    del out_b
    if self_search:                           # the other half: d2 is symmetric bit for bit
        h = i.numel()
        key = torch.empty(2 * h, dtype=torch.int64, device=dev)
        torch.add(j, i, alpha=m, out=key[:h])
        torch.add(i, j, alpha=m, out=key[h:])
    else:
        key = torch.add(j, i, alpha=m)
    del i, j
    return _sort_pairs(key, m)


def _squared_distance(q_axes, s_axes, a, b):
    """``((q[a] - s[b]) ** 2).sum(-1)`` in the input dtype, bit for bit.

    float32 / float64: per-axis 1-D gathers summed x + y, then + z: the order of ``sum(-1)`` over
    3 elements, about twice as fast. Other dtypes: the literal expression, since ``sum`` then
    accumulates in float32 and rounds once.
    """
    if q_axes[0].dtype not in (torch.float32, torch.float64):
        q = torch.stack([qk.index_select(0, a) for qk in q_axes], 1)
        s = torch.stack([sk.index_select(0, b) for sk in s_axes], 1)
        return ((q - s) ** 2).sum(-1)
    acc = None
    for qk, sk in zip(q_axes, s_axes):
        d = qk.index_select(0, a)
        d.sub_(sk.index_select(0, b))
        d.mul_(d)
        acc = d if acc is None else acc.add_(d)
    return acc


def _sort_pairs(key: torch.Tensor, m: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(i, j) sorted, from the keys i * m + j (int64: fine for n * m < 2**63).

    On the CPU numpy's vectorised sort is used: ~4x faster than torch.sort for int64 keys there
    (26 ms against 100 ms for 3.3M keys on 2 cores); elsewhere torch.sort (radix sort on CUDA).
    """
    if key.device.type == "cpu":
        key.numpy().sort()                    # in place
    else:
        key = torch.sort(key).values
    i = torch.div(key, m, rounding_mode="floor")
    key.sub_(i * m)
    return i, key


def _after_self(st: torch.Tensor, cnt: torch.Tensor, q0: int) -> None:
    """Self search, in place: column 0 (the query's own) keeps only sorted indices after a."""
    a = torch.arange(q0 + 1, q0 + 1 + st.shape[0], device=st.device, dtype=st.dtype)
    s0 = st[:, 0]
    e0 = s0 + cnt[:, 0]
    right = torch.minimum(torch.maximum(a, s0), e0)
    st[:, 0] = right
    cnt[:, 0] = e0 - right


def _candidate_chunks(qa: torch.Tensor, start: torch.Tensor, cnt: torch.Tensor, chunk: int,
                      idx_dtype: torch.dtype = torch.int64):
    """Yield (query, source) candidate index pairs in chunks of at most 2 * chunk.

    Entry e stands for the candidates (qa[e], start[e] + k) for 0 <= k < cnt[e].
    """
    if qa.numel() == 0:
        return
    if int(cnt.max()) > chunk:                # split entries longer than a chunk
        pieces = torch.clamp((cnt + (chunk - 1)) // chunk, min=1)
        rep = torch.repeat_interleave(torch.arange(cnt.numel(), device=cnt.device), pieces)
        k = torch.arange(rep.numel(), device=cnt.device) - (torch.cumsum(pieces, 0) - pieces)[rep]
        qa, start = qa[rep], start[rep] + k * chunk
        cnt = torch.clamp(cnt[rep] - k * chunk, max=chunk)
    cum = torch.cumsum(cnt, 0)
    total = int(cum[-1])
    if total == 0:
        return
    excl = cum - cnt
    if total <= 2 * chunk:
        bounds = [0, cnt.numel()]
    else:                                     # a chunk starts every `chunk` candidates
        cuts = torch.searchsorted(excl, torch.arange(chunk, total, chunk, device=cnt.device))
        bounds = sorted(set([0, cnt.numel()] + cuts.tolist()))
    for e0, e1 in zip(bounds[:-1], bounds[1:]):
        t = int(cum[e1 - 1] - excl[e0])
        if t == 0:
            continue
        # Candidate k of entry e sits at pos[e] + k and is (qa[e], shift[e] + pos[e] + k): qa and
        # shift are piecewise constant, so each is the running sum of its jumps, placed at the
        # entries' first positions (index_add_, since empty entries share a position: their
        # jumps telescope). Cheaper than repeat_interleave.
        pos = excl[e0:e1] - excl[e0]
        shift = (start[e0:e1] - pos).to(idx_dtype)
        q = qa[e0:e1].to(idx_dtype)
        jumps = torch.zeros(2, t + 1, dtype=idx_dtype, device=cnt.device)
        jumps[0].index_add_(0, pos, torch.diff(q, prepend=q.new_zeros(1)))
        jumps[1].index_add_(0, pos, torch.diff(shift, prepend=shift.new_zeros(1)))
        ab = torch.cumsum(jumps[:, :t], 1, dtype=idx_dtype)
        del jumps
        a, b = ab[0], ab[1]
        b += torch.arange(t, device=b.device, dtype=b.dtype)
        yield a, b


class _Grid:
    """Cell coordinates, keys, the start table (dense or compacted) and the column scan."""

    def __init__(self, lo, hi, K, row_divisions, rp, n_total, sparse):
        ext = [h - l for l, h in zip(lo, hi)]
        self.major = max(range(3), key=lambda k: ext[k])
        self.ay, self.az = [k for k in range(3) if k != self.major]
        self.K, self.rp, self.c = K, rp, rp / K
        self.P = (2 * K + 1) ** 2                 # columns scanned per query
        self.center = K * (2 * K + 1) + K         # the query's own column
        self.dense = False
        if sparse is not True:
            c, ay, az, mj = self.c, self.ay, self.az, self.major
            fy0, fz0 = math.floor(lo[ay] / c), math.floor(lo[az] / c)
            ny = math.floor(hi[ay] / c) - fy0 + 1 + 2 * K
            nz = math.floor(hi[az] / c) - fz0 + 1 + 2 * K
            budget = 4 * n_total + (1 << 20)
            rd = row_divisions
            while rd >= 1:                        # coarser major-axis cells if the table is too big
                cx = rp / rd
                fx0 = math.floor(lo[mj] / cx)
                nx = math.floor(hi[mj] / cx) - fx0 + 1
                if ny * nz * nx <= budget and nx < 2**20:
                    self.dense = True
                    self.cx, self.rd, self.fx0, self.nx = cx, rd, fx0, nx
                    self.fy0, self.fz0, self.ny, self.nz = fy0, fz0, ny, nz
                    break
                rd //= 2
            if not self.dense and sparse is False:
                raise ValueError("cell list: the dense start table would be too large (sparse=False)")
        if not self.dense:
            self.rd = row_divisions
            self.cx = rp / row_divisions
        self._width_table()

    def _width_table(self):
        """Half-widths (in major-axis cells) of the range to scan in each of the P columns, for a
        query in each of _QUANT x _QUANT bins of its own column; -inf for columns out of reach."""
        K, Q = self.K, _QUANT
        d = torch.arange(-K, K + 1, dtype=torch.float64)[None, :]
        k = torch.arange(Q, dtype=torch.float64)[:, None]
        # smallest gap to column (own + d) over the bin [k/Q, (k+1)/Q) of positions in the column
        gap = torch.where(d > 0, d - (k + 1) / Q, torch.where(d < 0, k / Q - d - 1, torch.zeros_like(d)))
        gap = torch.clamp(gap, min=0.0) * self.c                          # (Q, 2K+1)
        g2 = (gap ** 2)[:, None, :, None] + (gap ** 2)[None, :, None, :]  # (Qz, Qy, dz, dy)
        r2 = self.rp * self.rp
        w = torch.sqrt(torch.clamp(r2 - g2, min=0.0)) / self.cx + _SLACK
        w = torch.where(g2 < r2, w, torch.full_like(w, -math.inf))
        self.width = w.reshape(Q * Q, self.P).to(torch.float32)
        self._width_dev = {}

    def _widths(self, device, first_col):
        k = (device, first_col)
        if k not in self._width_dev:
            self._width_dev[k] = self.width[:, first_col:].contiguous().to(device)
        return self._width_dev[k]

    # -- coordinates ---------------------------------------------------------------------------
    def _cols(self, p64):
        ty, tz = p64[:, self.ay] / self.c, p64[:, self.az] / self.c
        fy, fz = torch.floor(ty), torch.floor(tz)
        return fy, fz, ty - fy, tz - fz

    def _dense_key(self, p64):
        fy, fz, _, _ = self._cols(p64)
        fx = torch.floor(p64[:, self.major] / self.cx)
        cy = (fy - self.fy0).long() + self.K
        cz = (fz - self.fz0).long() + self.K
        return (cz * self.ny + cy) * self.nx + (fx - self.fx0).long()

    def source_keys(self, s64, q64=None):
        """Linear cell keys of the sources (``q64``: the queries of a cross search, or None)."""
        if self.dense:
            return self._dense_key(s64)
        fy, fz, _, _ = self._cols(s64)
        fx = torch.floor(s64[:, self.major] / self.cx)
        # compacted columns: ranks of the distinct column coordinates (of sources and queries)
        # with gaps capped at K + 1, so offsets up to K stay exact and farther columns stay farther
        if q64 is not None:
            qy, qz, _, _ = self._cols(q64)
            fy_all, fz_all = torch.cat([fy, qy]), torch.cat([fz, qz])
        else:
            fy_all, fz_all = fy, fz
        self.uy, self.gy = _capped_ranks(fy_all, self.K)
        self.uz, self.gz = _capped_ranks(fz_all, self.K)
        self.sny = int(self.gy[-1]) + 2 * self.K + 1
        col = self._sparse_col(fy, fz)
        self.ucol = torch.unique(col)                                     # sorted
        self.ux = torch.unique(fx)                                        # sorted, float64
        self.snx = int(self.ux.numel())
        return torch.searchsorted(self.ucol, col) * self.snx + torch.searchsorted(self.ux, fx)

    def _sparse_cy_cz(self, fy, fz):
        cy = self.gy[torch.searchsorted(self.uy, fy)] + self.K
        cz = self.gz[torch.searchsorted(self.uz, fz)] + self.K
        return cy, cz

    def _sparse_col(self, fy, fz):
        cy, cz = self._sparse_cy_cz(fy, fz)
        return cz * self.sny + cy

    def query_sort_keys(self, q64):
        """A key that orders queries cell by cell (for memory locality only)."""
        if self.dense:
            return self._dense_key(q64)
        fy, fz, _, _ = self._cols(q64)
        return self._sparse_col(fy, fz)

    def build_table(self, key_sorted):
        if self.dense:
            size = self.ny * self.nz * self.nx
            counts = torch.bincount(key_sorted, minlength=size)
            start = torch.zeros(size + 1, dtype=torch.int64, device=key_sorted.device)
            torch.cumsum(counts, 0, out=start[1:])
            self.start = start
            K, ny, nx = self.K, self.ny, self.nx
            oz, oy = torch.meshgrid(torch.arange(2 * K + 1), torch.arange(2 * K + 1), indexing="ij")
            self.offsets = ((oz * ny + oy) * nx).reshape(-1).to(key_sorted.device)
        else:
            self.key_sorted = key_sorted
            K = self.K
            oz, oy = torch.meshgrid(torch.arange(-K, K + 1), torch.arange(-K, K + 1), indexing="ij")
            self.offsets = (oz * self.sny + oy).reshape(-1).to(key_sorted.device)

    # -- scan ----------------------------------------------------------------------------------
    def entries(self, q64, first_col: int = 0):
        """Scan ranges of a block of (sorted) queries in columns ``first_col..P-1``: start and
        length, each (B, P - first_col) int64."""
        fy, fz, uy, uz = self._cols(q64)
        Q = _QUANT
        bz = torch.clamp((uz * Q).long(), 0, Q - 1)
        by = torch.clamp((uy * Q).long(), 0, Q - 1)
        w = self._widths(q64.device, first_col).index_select(0, bz * Q + by)   # (B, P') cells
        offsets = self.offsets[first_col:]
        X = q64[:, self.major] / self.cx
        if self.dense:
            xr = (X - self.fx0).to(torch.float32)[:, None]               # < 2**20: error < 1/16 cell
            hi_lim = float(self.nx - 1)
            xl = torch.floor(xr - w).clamp_(0.0, hi_lim).long()
            xh = torch.floor(xr + w).clamp_(0.0, hi_lim).long()
            cy = (fy - self.fy0).long()
            cz = (fz - self.fz0).long()
            row = ((cz * self.ny + cy) * self.nx)[:, None] + offsets[None, :]
            st = self.start[row + xl]
            cnt = torch.clamp(self.start[row + xh + 1] - st, min=0)     # out-of-reach: xl > xh
            return st, cnt
        w64 = w.double()
        tlo = torch.floor(X[:, None] - w64)
        thi = torch.floor(X[:, None] + w64)
        cy, cz = self._sparse_cy_cz(fy, fz)
        col = (cz * self.sny + cy)[:, None] + offsets[None, :]
        ci = torch.searchsorted(self.ucol, col).clamp_(max=self.ucol.numel() - 1)
        found = (self.ucol[ci] == col) & torch.isfinite(w64)
        xl = torch.searchsorted(self.ux, tlo)                    # first cell >= tlo
        xh = torch.searchsorted(self.ux, thi, right=True)        # one past the last <= thi
        st = torch.searchsorted(self.key_sorted, ci * self.snx + xl)
        en = torch.searchsorted(self.key_sorted, ci * self.snx + xh)
        cnt = torch.where(found, torch.clamp(en - st, min=0), torch.zeros_like(st))
        st = torch.where(found, st, torch.zeros_like(st))
        return st, cnt


def _capped_ranks(f: torch.Tensor, K: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Sorted distinct values of ``f`` and their compacted coordinates, gaps capped at K + 1."""
    u = torch.unique(f)
    gaps = torch.clamp(u[1:] - u[:-1], max=float(K + 1)).long()
    g = torch.zeros(u.numel(), dtype=torch.int64, device=f.device)
    torch.cumsum(gaps, 0, out=g[1:])
    return u, g
