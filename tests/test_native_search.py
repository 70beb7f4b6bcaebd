"""The native (C++ / OpenMP) neighbour search backend against the brute-force oracle.

The pairs must be exactly those of the definition (tests/test_neighbours.py): bit for bit the
brute force's, sorted by (i, j), int64, self search without i == j. The extension is built here
if it is not cached yet (~30-60 s once per machine); a build failure fails the tests.
"""
from __future__ import annotations

import math
from pathlib import Path
from dataclasses import replace

import pytest
import torch

import sphgraph.nodes.search.native as native
from sphgraph.nodes.native_build import Extension
from sphgraph.nodes.errors import NodeError
from sphgraph.nodes.neighbours import NeighbourSearch
from sphgraph.nodes.search import BACKENDS, radius_pairs
from sphgraph.nodes.search.brute import radius_pairs_brute
from sphgraph.nodes.search.cell_list import _padded_radius
from sphgraph.nodes.search.native import NativeUnavailableError, native_available, radius_pairs_native
from tests.helpers import ctx, fluid_box, tank
from tests.test_neighbours import assert_same, assert_sorted, face_queries, lattice, random_points, \
    shell_points


@pytest.fixture(scope="module", autouse=True)
def built():
    ok, why = native_available()
    assert ok, f"the native extension does not build: {why}"


def both_widths(q, s, r):
    """native with 32- and 64-bit indices inside; both must equal the brute force."""
    want = radius_pairs_brute(q, s, r)
    for wide in (False, True):
        assert_same(radius_pairs_native(q, s, r, wide_index=wide), want)
    return want


def test_registered_backend():
    assert "native" in BACKENDS
    x = random_points(300, 0)
    assert_same(radius_pairs(x, None, 0.7, backend="native"), radius_pairs_brute(x, None, 0.7))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("n", [0, 1, 2, 500, 3000])
def test_random_self(dtype, n):
    x = random_points(n, n, scale=6.0, offset=-2.0).to(dtype)
    for r in (0.3, 0.9):
        got = radius_pairs_native(x, None, r)
        assert_same(got, radius_pairs_brute(x, None, r))
        if got[0].numel():
            assert_sorted(*got)
            assert bool((got[0] != got[1]).all())


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("n,m", [(0, 10), (10, 0), (1, 1), (2, 3000), (500, 700), (3000, 500)])
def test_random_cross(dtype, n, m):
    q = random_points(n, 1, scale=5.0, offset=-1.0).to(dtype)
    s = random_points(m, 2, scale=4.0, offset=0.0).to(dtype)
    for r in (0.25, 0.8):
        both_widths(q, s, r)


def test_the_sources_of_a_cross_search_are_kept_only_while_unchanged():
    """A cross search keeps its sources' side (the walls are searched against every step's
    fluid): the pairs stay the brute force's when the same sources come again, when they are
    written in place, through a view, when the radius changes, and for new queries."""
    g = torch.Generator().manual_seed(5)
    s = torch.rand(3000, 3, generator=g)
    for step in range(3):                          # the same sources, other queries
        q = torch.rand(700, 3, generator=g)
        both_widths(q, s, 0.06)
    both_widths(q, s, 0.09)                        # another radius
    s[:1500] += 0.01                               # in place: its version counter moves
    both_widths(q, s, 0.06)
    view = s[100:]
    view.mul_(0.5)                                 # through a view
    both_widths(q, s, 0.06)
    del view
    for _ in range(3):              # a dead tensor's memory taken by new sources: not theirs
        del s
        s = torch.rand(3000, 3, generator=g)
        both_widths(q, s, 0.06)
    s[5] = float("nan")                            # a write the kept sources must not hide
    with pytest.raises(ValueError):
        radius_pairs_native(q, s, 0.06)


def box_walls(spacing, layers, lo=(0.0, 0.0, 0.0), hi=(1.0, 0.6, 0.5)):
    """Wall samples of a closed box: ``layers`` lattice layers outside each face (a tank's)."""
    axes = [torch.arange(a - layers * spacing, b + (layers + 0.5) * spacing, spacing)
            for a, b in zip(lo, hi)]
    g = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    inside = ((g > torch.tensor(lo) - 0.5 * spacing) & (g < torch.tensor(hi) + 0.5 * spacing))
    return g[~inside.all(-1)].float()


@pytest.mark.parametrize("spacing", [0.05, 0.012])        # 1 536 and 70 000+ wall samples
def test_a_cross_search_skips_only_the_queries_no_source_reaches(spacing):
    """Against a tank's walls most queries have no source in reach and are left out unscanned
    (Sources::reachable); those near a wall, inside it, at its cells' faces or outside the
    grid are scanned: every pair is still the brute force's. Both sides of CACHED_SOURCES
    (queries in index order, or sorted by cell)."""
    walls = box_walls(spacing, 3)
    r = 2.0 * spacing
    g = torch.Generator().manual_seed(8)
    inside = torch.rand(3000, 3, generator=g) * torch.tensor([1.0, 0.6, 0.5])
    gaps = torch.tensor([0.0, 0.5, 0.99, 1.0, 1.01, 1.5, 2.5]) * r     # from each face
    near = []
    for axis in range(3):
        for gap in gaps.tolist():
            p = torch.rand(30, 3, generator=g) * torch.tensor([1.0, 0.6, 0.5])
            p[:, axis] = gap
            near.append(p.clone())
            p[:, axis] = torch.tensor([1.0, 0.6, 0.5])[axis] - gap
            near.append(p)
    outside = torch.rand(200, 3, generator=g) * 3.0 - 1.0              # beyond the walls too
    q = torch.cat([inside, *near, outside])
    want = both_widths(q, walls, r)
    assert 0 < torch.unique(want[0]).numel() < q.shape[0] // 2      # most queries reach none
    if spacing < 0.02:
        assert walls.shape[0] > 1 << 16


def test_a_query_whose_one_source_is_a_whole_radius_along_the_major_axis_is_scanned():
    """The pruning's reach along the major axis: isolated sources in a long box (x major) and
    queries just inside and outside the radius from each, along x and off it; the one pair
    of such a query sits up to D cells away along x (cells r'/D long), and must not be lost."""
    g = torch.Generator().manual_seed(9)
    s = torch.rand(400, 3, generator=g, dtype=torch.float64) * torch.tensor([40.0, 4.0, 4.0])
    r = 0.4
    dirs = torch.tensor([[1.0, 0, 0], [-1.0, 0, 0], [0.8, 0.6, 0], [-0.8, 0, 0.6]],
                        dtype=torch.float64)
    scales = torch.tensor([1 - 1e-4, 1 - 1e-5, 1 - 1e-6, 1 + 1e-5], dtype=torch.float64)
    q = (s[:, None, None, :] + r * scales[None, :, None, None] * dirs[None, None]).reshape(-1, 3)
    want = both_widths(q.float(), s.float(), r)
    assert want[0].numel() > 0


def test_clustered_points():
    g = torch.Generator().manual_seed(3)
    centres = torch.rand(6, 3, generator=g) * 8.0
    blobs = [c + torch.randn(300, 3, generator=g) * 0.05 for c in centres]
    x = torch.cat(blobs + [torch.rand(400, 3, generator=g) * 8.0])
    x = x[torch.randperm(x.shape[0], generator=g)]
    for r in (0.02, 0.1, 0.6):
        both_widths(x, None, r)
        both_widths(x[::7], x, r)


@pytest.mark.parametrize("r", [0.5, 0.25, 0.1, 0.3])
@pytest.mark.parametrize("factor", [1.0, 0.5, 0.125])
def test_lattice_on_cell_boundaries(r, factor):
    """Lattice spacing r, r/2, r/8: pairs at (about) exactly r, points on cell faces."""
    x = lattice(6, r * factor, origin=(-1.0, 0.0, 2.0))
    want = both_widths(x, None, r)
    if r in (0.5, 0.25) and factor == 1.0:                 # exactly representable: none at all
        assert want[0].numel() == 0
    probe = x[::7] + torch.tensor([0.0, 0.0, r * factor * 0.5])
    both_widths(probe, x, r)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_points_on_internal_cell_faces(dtype):
    """Coordinates at exact multiples of the native cell sizes (r' wide, r'/8 ... r' long)."""
    r = 0.2
    rp = _padded_radius(r, dtype, 3.0)
    k = torch.arange(-6, 7, dtype=torch.float64)
    pts = torch.cat([
        torch.stack(torch.meshgrid(k * rp, k * rp, k * rp / 8, indexing="ij"), -1).reshape(-1, 3),
        torch.stack(torch.meshgrid(k * rp / 8, k * rp / 2, k * rp, indexing="ij"), -1).reshape(-1, 3),
    ]).to(dtype)
    both_widths(pts, None, r)
    both_widths(pts[::5] + rp / 16, pts, r)


@pytest.mark.parametrize("r", [0.3, 1.0])
def test_pairs_just_inside_and_outside_radius(r):
    centres, shell = shell_points(12, r, seed=int(r * 10))
    want = both_widths(centres, shell, r)
    assert want[0].numel() > 12 * 34 * 2
    both_widths(shell, centres, r)
    both_widths(torch.cat([centres, shell[::3]]), None, r)
    c64, s64 = centres.double(), shell.double()
    both_widths(c64, s64, r)


def test_queries_far_away_and_huge_coordinates():
    s = random_points(500, 60, scale=2.0, offset=1.0)                     # in [1, 3]^3
    r = 0.4
    near = face_queries(s)
    both_widths(near, s, r)
    far = torch.tensor([[1e6, 2.0, 2.0], [2.0, -1e6, 2.0], [2.0, 2.0, 1e7], [-3e38, 3e38, 3e38],
                        [3e38, 2.0, 2.0], [2.0, 2.0, -3.4e38], [-50.0, -50.0, -50.0]])
    i, j = radius_pairs_native(far, s, r)
    assert i.numel() == 0 and j.numel() == 0
    both_widths(torch.cat([far, s[:5], far]), s, r)
    far64 = torch.tensor([[1e300, 0.0, 0.0], [0.0, -1e300, 1e300], [2.0, 2.0, 2.0]], dtype=torch.float64)
    both_widths(far64, s.double(), r)


def test_huge_coordinate_range():
    """Clusters 2e6 radii apart (the sparse, sorted-cells lookup) and points at +-3e38."""
    parts = [random_points(300, s, scale=1.0, offset=o) for s, o in ((10, -1e5), (11, 0.0), (12, 1e5))]
    parts.append(torch.tensor([[1e5, -1e5, 3e4], [-2e4, 7e4, -1e5]]))
    x = torch.cat(parts)
    for r in (0.1, 0.3):
        both_widths(x, None, r)
        both_widths(x[::5], x, r)
        both_widths(x.double(), None, r)
    far = torch.tensor([[3.0e38, -3.0e38, 0.0], [3.0e38, -3.0e38, 0.0], [-3.0e38, 1.0, 2.0]])
    i, j = radius_pairs_native(far, None, 1.0)
    assert i.tolist() == [0, 1] and j.tolist() == [1, 0]
    big = torch.tensor([[1e300, 0.0, 0.0], [1e300, 0.0, 0.0], [-1e300, 5.0, 0.0]], dtype=torch.float64)
    i, j = radius_pairs_native(big, None, 1.0)
    assert i.tolist() == [0, 1] and j.tolist() == [1, 0]


def test_elongated_boxes_coarser_cells():
    """Sparse boxes whose dense table needs coarser cells along the major axis (or none)."""
    g = torch.Generator().manual_seed(9)
    for extent in ((3.0, 3.0, 30.0), (10.0, 10.0, 300.0), (1.0, 200.0, 1.0)):
        x = torch.rand(400, 3, generator=g) * torch.tensor(extent)
        for r in (0.1, 0.7):
            both_widths(x, None, r)
            both_widths(x[:60] + 0.05, x, r)


def test_degenerate_sets():
    one = torch.tensor([[0.5, -0.25, 3.0]])
    e = torch.empty(0, 3)
    for q, s in ((e, None), (e, one), (one, e), (one, None), (e, e)):
        i, j = radius_pairs_native(q, s, 1.0)
        assert i.dtype == torch.int64 and j.dtype == torch.int64 and i.numel() == j.numel() == 0
    i, j = radius_pairs_native(one, one, 1.0)                    # cross search keeps i == j
    assert i.tolist() == [0] and j.tolist() == [0]
    tight = random_points(200, 5, scale=0.01, offset=0.3)        # all in one cell
    assert radius_pairs_native(tight, None, 1.0)[0].numel() == 200 * 199
    both_widths(tight, None, 1.0)
    dup = random_points(6, 6, scale=2.0).repeat(25, 1)           # 25 copies of each point
    dup = dup[torch.randperm(dup.shape[0], generator=torch.Generator().manual_seed(0))]
    both_widths(dup, None, 0.05)
    line = torch.zeros(300, 3)
    line[:, 1] = torch.linspace(-3.0, 3.0, 300)
    plane = random_points(400, 9, scale=3.0, offset=-1.5)
    plane[:, 2] = -0.75
    for x, r in ((line, 0.07), (plane, 0.2), (random_points(700, 8, scale=5.0, offset=-12.0), 0.6)):
        both_widths(x, None, r)
        both_widths(x[:50], x, r)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_rows_and_geometry_of_the_search_are_those_computed_after_it(dtype):
    """radius_rows_native's offsets are the pairs' run offsets, its dx and r pair_geometry's
    values bit for bit, for self and cross searches, both index widths, sets with no pairs."""
    from sphgraph.nodes.pairs import pair_geometry
    from sphgraph.nodes.rows import Rows
    x = random_points(3000, 31, scale=2.0).to(dtype)
    walls = random_points(800, 32, scale=2.5, offset=-0.2).to(dtype)
    one, e = x[:1], x[:0]
    cases = [(x, None, 0.2), (x, walls, 0.2), (x[:40], x, 0.3), (one, None, 0.2), (e, walls, 0.2),
             (x, e, 0.2), (x + 100.0, walls, 0.2)]
    for q, s, r in cases:
        for wide in (False, True):
            found = native.radius_rows_native(q, s, r, wide_index=wide)
            i, j = radius_pairs_native(q, s, r)
            assert torch.equal(found.i, i) and torch.equal(found.j, j)
            assert torch.equal(found.offsets, Rows(i, q.shape[0]).offsets)
            dx, dist = pair_geometry(q, i, q if s is None else s, j)
            assert found.dx.shape == dx.shape and found.dx.dtype == dtype
            assert torch.equal(found.dx, dx) and torch.equal(found.r, dist)
            assert native.radius_rows_native(q, s, r, geometry=False).dx is None


def test_independent_of_threads_and_input_layout():
    x = random_points(5000, 21, scale=5.0)
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = radius_pairs_native(x, None, 0.4)
        torch.set_num_threads(2)
        two = radius_pairs_native(x, None, 0.4)
    finally:
        torch.set_num_threads(threads)
    assert torch.equal(one[0], two[0]) and torch.equal(one[1], two[1])
    strided = torch.zeros(5000, 6)[:, ::2]                      # not contiguous
    strided.copy_(x)
    assert_same(radius_pairs_native(strided, None, 0.4), one)


def test_bad_arguments():
    x = random_points(10, 0)
    for r in (0.0, -1.0, math.nan, math.inf):
        with pytest.raises(ValueError, match="radius"):
            radius_pairs(x, None, r, backend="native")
    for bad in (math.nan, math.inf, -math.inf):
        y = x.clone()
        y[3, 1] = bad
        with pytest.raises(ValueError, match="query has 1 particle"):
            radius_pairs(y, None, 0.5, backend="native")
        with pytest.raises(ValueError, match="source has 1 particle"):
            radius_pairs(x, y, 0.5, backend="native")
        with pytest.raises(ValueError, match="non-finite"):
            radius_pairs(y[:0], y, 0.5, backend="native")
    with pytest.raises(ValueError, match="shape"):
        radius_pairs(x[:, :2], None, 0.5, backend="native")
    with pytest.raises(ValueError, match="float64"):
        radius_pairs(x, x.double(), 0.5, backend="native")
    with pytest.raises(ValueError, match="floating"):
        radius_pairs(x.long(), None, 0.5, backend="native")
    with pytest.raises(NativeUnavailableError, match="use backend cell_list"):
        radius_pairs(x.half(), None, 0.5, backend="native")


def test_unavailable_is_one_clear_error(monkeypatch):
    def fail():
        raise RuntimeError("Error building extension 'sphgraph_native_cell_list': [1/2] c++ -MMD "
                           "-O3 ...\nFAILED: native_cell_list.o\nnative_cell_list.cpp:12:3: error: "
                           "'x' was not declared in this scope\nninja: build stopped")
    e = native.EXTENSION
    monkeypatch.setattr(native, "EXTENSION", Extension(e.name, e.source, e.what, build=fail))
    ok, why = native_available()
    assert not ok and "\n" not in why
    assert why == ("RuntimeError: Error building extension 'sphgraph_native_cell_list': "
                   "native_cell_list.cpp:12:3: error: 'x' was not declared in this scope")
    x = random_points(20, 0)
    with pytest.raises(NativeUnavailableError) as e:
        radius_pairs(x, None, 0.5, backend="native")
    msg = str(e.value)
    assert isinstance(e.value, ValueError) and "\n" not in msg
    assert "native backend is unavailable" in msg and "use backend cell_list" in msg
    node = NeighbourSearch("nb", NeighbourSearch.Params(backend="native"))
    p = fluid_box((0.0, 0.0, 0.0), (0.05, 0.05, 0.05), 0.01)
    with pytest.raises(NodeError, match="param 'backend'.*use backend cell_list"):
        node.run(ctx(), p, None)


def test_missing_compiler_is_reported(monkeypatch, tmp_path):
    """A real build with a compiler that does not exist: a one-line reason, no traceback."""
    e = native.EXTENSION
    monkeypatch.setattr(native, "EXTENSION",
                        Extension("sphgraph_native_cell_list_nocompiler", e.source, e.what))
    monkeypatch.setenv("TORCH_EXTENSIONS_DIR", str(tmp_path))
    monkeypatch.setenv("CXX", str(tmp_path / "no-such-c++"))
    ok, why = native_available()
    assert not ok and "no C++ compiler" in why and "\n" not in why


def test_dam_break_step_same_pairs_as_cell_list():
    """A moving, jittered dam break with walls: the neighbour node with backend native gives
    the cell list's pairs (fluid-fluid and fluid-wall) at every step."""
    p = fluid_box((0.0, 0.0, 0.0), (0.1, 0.1, 0.05), 0.01, velocity=(0.6, -0.2, 0.1), jitter=0.1)
    b = tank(p, (0.0, 0.0, 0.0), (0.6, 0.4, 0.05))
    nodes = {k: NeighbourSearch(k, NeighbourSearch.Params(backend=k, skin=0.0))
             for k in ("native", "cell_list")}
    g = torch.Generator().manual_seed(4)
    x = p.x
    for step in range(4):
        got = {k: node.run(ctx(), p, b)["neighbours"] for k, node in nodes.items()}
        a, c = got["native"], got["cell_list"]
        assert a.i.numel() > 10 * p.n and a.bi.numel() > 0
        for f in ("i", "j", "bi", "bj", "dx", "r", "bdx", "br"):    # the search's own geometry
            assert torch.equal(getattr(a, f), getattr(c, f)), f       # is pair_geometry's
        for rows in ("rows", "wall_rows"):
            assert torch.equal(getattr(a, rows).offsets, getattr(c, rows).offsets), rows
        x = x + (torch.rand(x.shape, generator=g) - 0.5) * 0.004
        p = replace(p, x=x)


def test_with_the_native_kernels_off_the_geometry_is_the_torch_paths(monkeypatch):
    """SPHGRAPH_NATIVE=0 keeps every pair quantity on the torch path, the geometry of a native
    search included: the node's dx and r are pair_geometry's torch values."""
    from sphgraph.nodes.pairs import pair_geometry
    p = fluid_box((0.0, 0.0, 0.0), (0.1, 0.1, 0.05), 0.01, velocity=(0.6, -0.2, 0.1), jitter=0.1)
    b = tank(p, (0.0, 0.0, 0.0), (0.6, 0.4, 0.05))
    monkeypatch.setenv("SPHGRAPH_NATIVE", "0")
    node = NeighbourSearch("nb", NeighbourSearch.Params(backend="native", skin=0.0))
    nb = node.run(ctx(), p, b)["neighbours"]
    dx, r = pair_geometry(p.x, nb.i, p.x, nb.j)
    bdx, br = pair_geometry(p.x, nb.bi, b.x, nb.bj, b.axes)
    for got, want in ((nb.dx, dx), (nb.r, r), (nb.bdx, bdx), (nb.br, br)):
        assert torch.equal(got, want)


def test_bench_row():
    from sphgraph.runtime.bench.neighbours import bench_size
    rows = bench_size(3000, ("cell_list", "native"), torch.device("cpu"), 1, 0, 128)
    row = next(r for r in rows if r["backend"] == "native")
    assert row["status"] == "ok" and row["exact"] is True and row["pairs"] > 0
    assert row["time_vs_cell_list"] > 0


def test_auto_backend_is_native_on_the_cpu_and_cell_list_without_it(monkeypatch):
    """The node's default backend: native when it builds (same pairs as cell_list), else
    cell_list with one warning naming the node and the reason; never an error."""
    assert NeighbourSearch.Params().backend == "auto"
    p = fluid_box((0.0, 0.0, 0.0), (0.06, 0.05, 0.04), 0.01, jitter=0.1)
    b = tank(p, (0.0, 0.0, 0.0), (0.2, 0.2, 0.2))
    ref = NeighbourSearch("ref", NeighbourSearch.Params(backend="cell_list")).run(ctx(), p, b)
    c = ctx()
    auto = NeighbourSearch("nb", NeighbourSearch.Params())
    got = auto.run(c, p, b)["neighbours"]
    assert auto.backend == "native" and not c.warnings
    for f in ("i", "j", "bi", "bj"):
        assert torch.equal(getattr(got, f), getattr(ref["neighbours"], f)), f

    failed = Extension(native.EXTENSION.name, native.EXTENSION.source, native.EXTENSION.what)
    failed.error = "RuntimeError: no C++ compiler"
    monkeypatch.setattr(native, "EXTENSION", failed)
    c = ctx()
    fallback = NeighbourSearch("nb", NeighbourSearch.Params())
    got = fallback.run(c, p, b)["neighbours"]
    assert fallback.backend == "cell_list"
    assert len(c.warnings) == 1 and "node 'nb'" in c.warnings[0] \
        and "no C++ compiler" in c.warnings[0]
    for f in ("i", "j", "bi", "bj"):
        assert torch.equal(getattr(got, f), getattr(ref["neighbours"], f)), f


def test_a_killed_builders_lock_never_stops_the_next_process():
    """A build process killed mid-way leaves torch's ``lock`` file behind, which used to make
    every later process wait on it for ever (a CI run hung on one). A finished build is now
    imported without any lock: a fresh process with a stale lock in both build folders loads
    both extensions at once; and the builder itself serialises on an flock, not that file."""
    import subprocess
    import sys
    from sphgraph.nodes.native_build import NEIGHBOUR_SEARCH, PAIR_KERNELS, build_directory
    stale = []
    for ext in (NEIGHBOUR_SEARCH, PAIR_KERNELS):
        ext.load()
        assert ext.module is not None, ext.error
        folder = build_directory(ext.name, ext.source)
        assert (folder / f"{ext.name}.so").is_file()
        lock = folder / "build" / "lock"
        lock.parent.mkdir(parents=True, exist_ok=True)
        lock.write_text("")
        stale.append(lock)
    try:
        code = ("from sphgraph.nodes.native_build import NEIGHBOUR_SEARCH as a, PAIR_KERNELS as b\n"
                "for e in (a, b):\n    e.load()\n    assert e.module is not None, e.error\n"
                "print('loaded')")
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                             timeout=120)
        assert out.returncode == 0 and "loaded" in out.stdout, out.stderr
        assert "compiling" not in out.stderr
    finally:
        for lock in stale:
            lock.unlink(missing_ok=True)


def test_loading_finished_builds_imports_no_build_machinery(tmp_path, monkeypatch):
    """The default build root is torch's own (``cpp_extension.get_default_build_root``, also
    under another cache home), found without importing ``torch.utils.cpp_extension``: that
    import pulls in setuptools (0.03 s in a run's process), which a process loading finished
    builds paid in its first run's step loop. Both builds are made here first, so that the
    fresh process only loads them."""
    import subprocess
    import sys
    from torch.utils import cpp_extension
    from sphgraph.nodes.native_build import NEIGHBOUR_SEARCH, PAIR_KERNELS, default_build_root
    for ext in (NEIGHBOUR_SEARCH, PAIR_KERNELS):
        ext.load()
        assert ext.module is not None, ext.error
    assert default_build_root() == cpp_extension.get_default_build_root()
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    assert default_build_root() == cpp_extension.get_default_build_root()
    assert default_build_root().startswith(str(tmp_path / "cache"))
    monkeypatch.undo()
    code = ("import sys\n"
            "from sphgraph.nodes.native_build import NEIGHBOUR_SEARCH as a, PAIR_KERNELS as b\n"
            "for e in (a, b):\n    e.load()\n    assert e.module is not None, e.error\n"
            "print(sorted(m for m in sys.modules if m.startswith(('setuptools', "
            "'torch.utils.cpp_extension'))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]", out.stdout


def test_a_builds_folder_is_named_for_its_source_and_the_headers_it_includes(tmp_path,
                                                                            monkeypatch):
    """An extension whose source includes headers of the package (the guide's kernels) is
    rebuilt when any of them changes: they are digested with it; a missing header is one clear
    error naming it."""
    from sphgraph.nodes.native_build import GUIDE_KERNELS, build_directory, source_files
    names = [f.name for f in source_files(GUIDE_KERNELS.source)]
    assert names[0] == "native_guide.cpp" and {"guide_solve.h", "guide_common.h"} <= set(names)
    monkeypatch.setenv("TORCH_EXTENSIONS_DIR", str(tmp_path / "builds"))
    (tmp_path / "a.cpp").write_text('#include "b.h"\nint f() { return g(); }\n')
    (tmp_path / "b.h").write_text('#pragma once\n#include "c.h"\n')
    (tmp_path / "c.h").write_text("inline int g() { return 1; }\n")
    assert [f.name for f in source_files(tmp_path / "a.cpp")] == ["a.cpp", "b.h", "c.h"]
    before = build_directory("x", tmp_path / "a.cpp")
    (tmp_path / "c.h").write_text("inline int g() { return 2; }\n")
    after = build_directory("x", tmp_path / "a.cpp")
    assert before != after and before.parent == after.parent
    (tmp_path / "c.h").unlink()
    with pytest.raises(FileNotFoundError, match=r"c\.h \(included by b\.h\)"):
        build_directory("x", tmp_path / "a.cpp")


def test_the_builds_run_side_by_side_and_each_says_what_it_gave():
    """``build_all`` (what scripts/setup.sh runs) builds the extensions at once, one per worker:
    two builds that each wait for the other at a barrier both finish (one after the other,
    the barrier would time out and both would fail); a build that fails is reported with its
    one-line reason, and the status stays 0 (the torch paths serve without it)."""
    import threading
    from sphgraph.nodes.native_build import Extension, build_all
    meet = threading.Barrier(2, timeout=30)

    def build(value):
        def run():
            meet.wait()
            return value
        return run

    def broken():
        raise RuntimeError("no C++ compiler: 'c++' is not on PATH")

    a = Extension("a", Path("a.cpp"), "kernels a", build=build("A"))
    b = Extension("b", Path("b.cpp"), "kernels b", build=build("B"))
    c = Extension("c", Path("c.cpp"), "kernels c", build=broken)
    said = []
    assert build_all((a, b, c), workers=2, say=said.append) == 0
    assert (a.module, b.module, a.error, b.error) == ("A", "B", None, None)
    assert sorted(line.split(" (")[0] for line in said) == [
        "kernels a: ready", "kernels b: ready", "kernels c: unavailable"]
    assert "no C++ compiler" in c.error and any("no C++ compiler" in s for s in said)
