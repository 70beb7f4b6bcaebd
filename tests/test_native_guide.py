"""The native guide-grid kernels (nodes/control/native_guide.cpp) against their torch bodies:
the particles' deposit bit for bit (the same float32 operations in the same order), the
screened Poisson solve within float32 rounding (its dot products sum in another order) with
the same iteration count, the Gaussian smoothing against the grouped convolutions and the
trilinear sampling against grid_sample within float32 rounding, on random grids and on the
grids of a guided run; the correction's per-cell terms and the whole correction (a coarsened
solve) against their torch bodies within float32 rounding; the /guide record's decoding bit
for bit and its errors; and SPHGRAPH_NATIVE=0 runs the torch path."""
import base64

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from sphgraph.nodes.control import guide_grid, guide_region, guide_solve, guide_track
from sphgraph.nodes.control.guide_block import Block
from sphgraph.nodes.control.guide_grid import GuideGrid
from sphgraph.nodes.control.guide_solve import screened_poisson, screened_poisson_torch
from sphgraph.nodes.native_build import GUIDE_KERNELS
from tests.helpers import built

WALLS = ((0.0, 0.0, 0.0), (1.6, 0.4, 0.59))


@pytest.fixture(scope="module")
def ext():
    return built(GUIDE_KERNELS)


def particles(n, seed):
    g = torch.Generator().manual_seed(seed)
    # some beyond the grid and the walls on every side
    x = torch.rand(n, 3, generator=g) * torch.tensor([1.7, 0.45, 0.64]) - 0.02
    return x, torch.randn(n, 3, generator=g)


@pytest.mark.parametrize("spacing", [0.032258, 0.045454, 0.0227, 0.01])
@pytest.mark.parametrize("walls", [WALLS, None])
def test_native_deposit_is_the_torch_deposit_bit_for_bit(ext, spacing, walls):
    grid = GuideGrid((0.0, 0.0, 0.0), 0.0227, (72, 18, 26), 0.045, walls)
    x, v = particles(5000, seed=int(spacing * 1e4))
    want = grid.deposit_torch(grid._inside_walls(x, spacing), v, spacing)
    got = grid.deposit(x, v, spacing)
    assert got.shape == want.shape == (4, 72, 18, 26)
    assert torch.equal(got, want)
    # and it is the deposit: each particle inside the grid adds its cube's volume in cells
    assert float(want[0].sum()) > 0


@pytest.mark.parametrize("spacing", [0.045454, 0.0183, 0.01])
@pytest.mark.parametrize("walls", [WALLS, None])
@pytest.mark.parametrize("where", ["corner", "middle", "beyond", "everywhere"])
def test_fields_over_the_particles_box_are_the_whole_grids_bit_for_bit(ext, spacing, walls,
                                                                        where):
    """GuideGrid.fields deposits and smooths over the box its particles reach: the same values
    as the deposit and smoothing over the whole grid, bit for bit, wherever the fluid is (a
    corner, the middle, partly beyond the grid, everywhere)."""
    grid = GuideGrid((0.0, 0.0, 0.0), 0.0227, (72, 18, 26), 0.045, walls)
    g = torch.Generator().manual_seed(7)
    n = 4000
    lo, size = {"corner": ((0.0, 0.0, 0.0), (0.3, 0.15, 0.2)),
                "middle": ((0.6, 0.1, 0.2), (0.3, 0.15, 0.2)),
                "beyond": ((1.4, 0.3, -0.05), (0.4, 0.2, 0.2)),
                "everywhere": ((-0.02, -0.02, -0.02), (1.7, 0.45, 0.64))}[where]
    x = torch.tensor(lo) + torch.rand(n, 3, generator=g) * torch.tensor(size)
    v = torch.randn(n, 3, generator=g)
    box = grid.reach_box(x, spacing)
    assert (box is None) == (where == "everywhere")
    want = grid.smooth(grid.deposit(x, v, spacing))
    got = grid.fields(x, v, spacing)
    assert torch.equal(got, want) and float(want[0].sum()) > 0
    if box is not None:                     # and the box holds every non-zero value
        (i, j, k), (a, b, c) = box
        inside = torch.zeros_like(want[0], dtype=torch.bool)
        inside[i:i + a, j:j + b, k:k + c] = True
        assert not bool(want[:, ~inside].any())


@pytest.mark.parametrize("walls", [WALLS, None])
@pytest.mark.parametrize("where", ["middle", "beyond", "outside", "far", "everywhere", "none",
                                   "one", "few"])
def test_the_one_call_deposit_is_the_walls_box_and_deposit_in_steps(ext, walls, where):
    """fields_block's one native call (deposit_reach) gives the block the three steps gave:
    the positions moved inside the walls, their reach box (Python's arithmetic) and the
    deposit over it, smoothed; the same cells and values bit for bit, for fluid in the middle,
    partly or wholly beyond the grid, everywhere, or no particles at all."""
    grid = GuideGrid((0.0, 0.0, 0.0), 0.0227, (72, 18, 26), 0.045, walls)
    g = torch.Generator().manual_seed(11)
    n = {"none": 0, "one": 1, "few": 7}.get(where, 3001)   # the 8-particle blocks' tail too
    lo, size = {"middle": ((0.6, 0.1, 0.2), (0.3, 0.15, 0.2)),
                "beyond": ((1.4, 0.3, -0.05), (0.4, 0.2, 0.2)),
                "outside": ((2.0, 0.1, 0.1), (0.2, 0.1, 0.1)),
                "everywhere": ((-0.02, -0.02, -0.02), (1.7, 0.45, 0.64)),
                "far": ((0.3, 0.1, 0.1), (0.3, 0.1, 0.1)),
                "none": ((0.0, 0.0, 0.0), (1.0, 1.0, 1.0)),
                "one": ((0.6, 0.1, 0.2), (0.3, 0.15, 0.2)),
                "few": ((0.6, 0.1, 0.2), (0.3, 0.15, 0.2))}[where]
    x = torch.tensor(lo) + torch.rand(n, 3, generator=g) * torch.tensor(size)
    if where == "far":        # one particle far beyond the grid (a cell index past int64)
        x[3, 0], x[5, 1] = 3e17, -1e20
    v = torch.randn(n, 3, generator=g)
    for spacing in (0.032258, 0.045454):
        xd = grid._inside_walls(x, spacing)
        box = grid.reach_box(xd, spacing, inside=True)
        want = grid.smooth(grid._deposit(xd, v, spacing, box))
        got = grid.fields_block(x, v, spacing)
        assert got.start == ((0, 0, 0) if box is None else tuple(box[0]))
        assert torch.equal(got.values, want)


def test_native_deposit_of_no_particles_is_zero(ext):
    grid = GuideGrid((0.0, 0.0, 0.0), 0.01, (4, 5, 6), 0.01, None)
    got = grid.deposit(torch.zeros(0, 3), torch.zeros(0, 3), 0.01)
    assert got.shape == (4, 4, 5, 6) and not bool(got.any())


def poisson_problem(shape, seed):
    g = torch.Generator().manual_seed(seed)
    a = (torch.rand(shape, generator=g) * 1.2).clamp_min(0.02)
    rhs = torch.randn(shape, generator=g) * (torch.rand(shape, generator=g) > 0.7)
    return a, rhs


@pytest.mark.parametrize("shape", [(72, 18, 26), (2, 2, 2), (5, 1, 7), (30, 30, 30)])
@pytest.mark.parametrize("tolerance", [1e-2, 1e-6])
def test_native_poisson_solve_is_the_torch_solve(ext, shape, tolerance):
    a, rhs = poisson_problem(shape, seed=sum(shape))
    want = screened_poisson_torch(a, rhs, 0.0227, 0.45, tolerance, 1000)
    got = screened_poisson(a, rhs, 0.0227, 0.45, tolerance, 1000)
    assert want.converged and got.converged
    assert abs(got.iterations - want.iterations) <= 1
    scale = float(want.psi.abs().max())
    assert float((got.psi - want.psi).abs().max()) <= 1e-4 * scale
    # and it solves the system, by an operator written here: -div(a grad psi) + a psi / L^2
    # = -rhs to the tolerance (|A psi + rhs| / |rhs|), or to what float32 fields resolve
    # (the recursive residual drifts from the true one by up to about 3e-5 here)
    r = operator(a.double(), got.psi.double(), 0.0227, 0.45) + rhs.double()
    assert float(r.norm() / rhs.double().norm()) <= max(1.01 * tolerance, 1e-4)


def operator(a, p, cell, length):
    out = a * p / length ** 2
    for k in range(3):
        n = a.shape[k]
        if n < 2:
            continue
        hi, lo = (slice(None),) * k + (slice(1, n),), (slice(None),) * k + (slice(0, n - 1),)
        flux = 0.5 * (a[hi] + a[lo]) * (p[hi] - p[lo]) / cell ** 2
        out[lo] -= flux
        out[hi] += flux
    return out


def test_native_poisson_solve_stops_at_the_iteration_limit_and_on_zero(ext):
    a, rhs = poisson_problem((20, 20, 20), seed=3)
    want = screened_poisson_torch(a, rhs, 0.01, 0.3, 1e-12, 7)
    got = screened_poisson(a, rhs, 0.01, 0.3, 1e-12, 7)
    assert got.iterations == want.iterations == 7 and not got.converged
    assert abs(got.residual - want.residual) <= 1e-5
    zero = screened_poisson(a, torch.zeros_like(rhs), 0.01, 0.3, 1e-2, 50)
    assert zero.iterations == 0 and zero.converged and not bool(zero.psi.any())


def test_native_off_runs_the_torch_path(monkeypatch):
    monkeypatch.setenv("SPHGRAPH_NATIVE", "0")
    assert guide_grid.native_kernels() is None
    a, rhs = poisson_problem((10, 10, 10), seed=5)
    want = screened_poisson_torch(a, rhs, 0.01, 0.3, 1e-3, 100)
    got = screened_poisson(a, rhs, 0.01, 0.3, 1e-3, 100)
    assert torch.equal(got.psi, want.psi) and got.iterations == want.iterations


@pytest.mark.parametrize("sigma_cells", [0.2, 0.5, 1.0, 2.3])
@pytest.mark.parametrize("shape", [(72, 18, 26), (3, 1, 9), (1, 1, 1)])
def test_native_smoothing_is_the_convolution(ext, sigma_cells, shape):
    cell = 0.02
    grid = GuideGrid((0.0, 0.0, 0.0), cell, shape, sigma_cells * cell, None)
    f = torch.rand(4, *shape, generator=torch.Generator().manual_seed(len(shape) + shape[0]))
    f[:, : shape[0] // 2] = 0.0                       # an empty half: the zeros beyond the grid
    want, got = grid.smooth_torch(f), grid.smooth(f)
    assert got.shape == want.shape == f.shape
    assert torch.allclose(got, want, rtol=1e-5, atol=1e-6)
    if grid.taps("cpu").numel() > 1 and shape[0] > 2:
        assert not torch.equal(got, f)                # it did smooth
    # mass is kept away from the faces (normalised taps), lost only through them
    assert float(got.sum()) <= float(f.sum()) * (1 + 1e-5)


@pytest.mark.parametrize("shape", [(72, 18, 26), (5, 1, 7), (2, 2, 2)])
def test_native_sampling_is_grid_sample(ext, shape):
    grid = GuideGrid((0.1, -0.2, 0.3), 0.03, shape, 0.03, None)
    gen = torch.Generator().manual_seed(sum(shape))
    f = torch.randn(4, *shape, generator=gen)
    hi = torch.tensor(grid.hi)
    lo = torch.tensor(grid.lo)
    # points inside, on the half cell beyond the outermost centres, and outside the grid
    x = lo - 0.05 + torch.rand(3000, 3, generator=gen) * (hi - lo + 0.1)
    want, got = grid.sample_torch(f, x), grid.sample(f, x)
    assert got.shape == want.shape == (3000, 4)
    # (grid_sample's coordinates go through [-1, 1] and back: float32 rounding of the position)
    assert torch.allclose(got, want, rtol=1e-4, atol=5e-5)
    # at the cell centres it is the field itself
    centres = grid.centres("cpu")
    assert torch.allclose(grid.sample(f, centres), f.reshape(4, -1).t(), atol=1e-4)
    assert grid.sample(f, torch.zeros(0, 3)).shape == (0, 4)


@pytest.mark.parametrize("start", [(0, 0, 0), (3, 1, 2)])
def test_the_applied_change_is_the_sampled_change_bit_for_bit(ext, start, monkeypatch):
    """apply_change's one pass (v + dv, the count with S > 0, max |dv|) is the sampling and
    the tensor operations it replaces, bit for bit, with points outside the grid (S = 0
    there), a NaN velocity change (the maximum is NaN) and no points at all."""
    grid = GuideGrid((0.1, -0.2, 0.3), 0.03, (40, 12, 17), 0.03, None)
    gen = torch.Generator().manual_seed(7)
    f = torch.randn(4, 30, 10, 14, generator=gen)
    f[3] = f[3].abs() * (torch.rand(30, 10, 14, generator=gen) > 0.3)
    lo, hi = torch.tensor(grid.lo), torch.tensor(grid.hi)
    x = lo - 0.05 + torch.rand(9001, 3, generator=gen) * (hi - lo + 0.1)
    v = torch.randn(9001, 3, generator=gen)

    def torch_body(f, x, v):
        d = grid.sample(f, x, start)
        dv = d[:, :3]
        largest = float(guide_grid.magnitude(dv, -1).max()) if x.shape[0] else 0.0
        return v + dv, int((d[:, 3] > 0).sum()), largest

    got, want = grid.apply_change(f, x, v, start), torch_body(f, x, v)
    assert torch.equal(got[0], want[0]) and got[1:] == want[1:]
    assert 0 < got[1] < 9001 and got[2] > 0
    bad = f.clone()
    bad[1, 4, 5, 6] = float("nan")
    got, want = grid.apply_change(bad, x, v, start), torch_body(bad, x, v)
    assert torch.equal(got[0].isnan(), want[0].isnan()) and np.isnan(got[2]) and np.isnan(want[2])
    assert got[1] == want[1]
    empty = grid.apply_change(f, x[:0], v[:0], start)
    assert empty[0].shape == (0, 3) and empty[1:] == (0, 0.0)
    monkeypatch.setenv("SPHGRAPH_NATIVE", "0")          # the torch path, float64 v included
    v64 = v.double()
    fallback = grid.apply_change(f, x, v64, start)
    assert fallback[0].dtype == torch.float64 and fallback[1] == want[1]


def guide_fields(shape, seed):
    """(lr, hr, w, s): smoothed-looking fields with empty cells (phi below the velocity floor),
    partly filled ones and full ones, and a region weight falling to zero."""
    g = torch.Generator().manual_seed(seed)

    def one():
        phi = (torch.rand(shape, generator=g) * 1.4 - 0.2).clamp(0.0, 1.0)
        return torch.cat([phi[None], torch.randn(3, *shape, generator=g) * phi])

    w = (torch.rand(shape, generator=g) * 1.5 - 0.25).clamp(0.0, 1.0)
    return one(), one(), w, (w > 0).float()


def restrict(f, factor):
    """avg_pool3d over factor^3 cells, a last partial cell over those it holds (the torch
    path's restriction, guide_solve.coarsened_screened_poisson)."""
    if factor == 1:
        return f
    return F.avg_pool3d(f[None, None], factor, ceil_mode=True)[0, 0]


def prolong(psi, factor, shape):
    """Trilinear interpolation back to the fine cells (the torch path's)."""
    if factor == 1:
        return psi
    fine = F.interpolate(psi[None, None], scale_factor=factor, mode="trilinear",
                         align_corners=False)[0, 0]
    return fine[:shape[0], :shape[1], :shape[2]]


def blocks(shape, seed):
    """(lr, hr, w, s): the preview's and the HR fields as blocks (zero outside them), one of
    them touching the grid's faces."""
    lr, hr, w, s = guide_fields(shape, seed)
    lr_box = (tuple(n // 4 for n in shape), tuple(max(n // 4 + 1, n - n // 3) for n in shape))
    start = tuple(n // 3 for n in shape)
    stop = tuple(max(a + 1, n) for a, n in zip(start, shape))
    lr_block, hr_block = Block.crop(lr, *lr_box), Block.crop(hr, start, stop)
    return lr_block, hr_block, w, s


@pytest.mark.parametrize("shape", [(72, 18, 26), (5, 1, 7), (2, 2, 2), (31, 12, 9)])
@pytest.mark.parametrize("factor", [1, 2, 3])
@pytest.mark.parametrize("rate_x", [0.0, 125.0])
def test_native_correction_terms_are_the_torch_terms(ext, shape, factor, rate_x):
    """The per-cell terms before the solve, averaged onto the solve's grid (partial coarse
    cells at the far faces), computed over the work box alone; after it, psi interpolated back,
    its gradient and the velocity change over the HR block alone: the torch terms over the
    whole grid, restricted and cropped."""
    factor = min(factor, *shape)
    lb, block, w, s = blocks(shape, seed=sum(shape) + factor)
    lr, hr = lb.whole(shape), block.whole(shape)
    a_t, rhs_t, sums_t = guide_solve.sources_torch(lr, hr, w, rate_x)
    a_t, rhs_t = restrict(a_t, factor), restrict(rhs_t, factor)
    a_n, rhs_n, sums_n = ext.guide_sources(lb.values, list(lb.start), block.values,
                                           list(block.start), w, factor, rate_x,
                                           guide_solve.A_FLOOR, guide_grid.PHI_FLOOR,
                                           guide_solve.CHI_FULL)
    if factor == 1:
        assert torch.equal(a_n, a_t)
    assert torch.allclose(a_n, a_t, rtol=1e-6, atol=0.0)
    assert torch.allclose(rhs_n, rhs_t, rtol=1e-5, atol=1e-6 * float(rhs_t.abs().max()))
    assert sums_n == pytest.approx(sums_t, rel=1e-5)
    grid = GuideGrid((0.0, 0.0, 0.0), 0.0227, shape, 0.0227, None)
    psi = torch.randn(a_t.shape, generator=torch.Generator().manual_seed(7)) * 0.01
    crop = (lambda f: Block.crop(f, block.start, block.stop).values)
    for p, speed in [(None, 1.0), (psi, 1e3), (psi, 0.3)]:       # none, unclamped, clamped
        fine = None if p is None else prolong(p, factor, shape)
        dv_t, gs_t = guide_solve.velocity_torch(grid, lr, hr, w, s, fine, 0.4, speed)
        dv_n, big_n = ext.guide_velocity(lb.values, list(lb.start), block.values,
                                         list(block.start), w, s,
                                         torch.empty(0) if p is None else p, factor,
                                         grid.cell, 0.4, speed, guide_grid.PHI_FLOOR,
                                         guide_solve.CHI_FULL)
        want = crop(dv_t)
        assert dv_n.shape == (4, *block.values.shape[1:])
        assert torch.allclose(dv_n[:3], want, rtol=1e-4,
                              atol=1e-5 * float(want.abs().max()) + 1e-12)
        assert torch.equal(dv_n[3], crop(s[None])[0])
        assert big_n == pytest.approx(float(crop(gs_t[None]).max()), rel=1e-4, abs=1e-12)
    # and it is the correction: where W = 0 and S = 0 nothing changes; the clamp holds
    assert not bool(dv_n[:3, (crop(w[None])[0] == 0) & (crop(s[None])[0] == 0)].any())
    assert big_n <= 0.3 * (1 + 1e-6)


def test_a_coarse_cell_beyond_the_fluid_is_the_floor_and_no_source(ext):
    """Cells outside the box of both blocks are not visited: on the solve's grid they hold the
    mobility floor and no source, the average the torch path makes of them."""
    shape = (20, 10, 12)
    lr = torch.zeros(4, *shape)
    lr[0, 2:5, 2:5, 2:5] = 0.8
    lb = Block.crop(lr, (2, 2, 2), (5, 5, 5))
    block = Block(torch.zeros(4, 3, 3, 3), (3, 3, 3))
    w = torch.ones(shape)
    a, rhs, sums = ext.guide_sources(lb.values, [2, 2, 2], block.values, [3, 3, 3], w, 2,
                                     10.0, guide_solve.A_FLOOR, guide_grid.PHI_FLOOR,
                                     guide_solve.CHI_FULL)
    assert a.shape == (10, 5, 6)
    assert float(a[5:].min()) == float(a[5:].max()) == pytest.approx(guide_solve.A_FLOOR)
    assert not bool(rhs[5:].any()) and float(rhs[1, 1, 1]) == pytest.approx(-0.8 * 10.0)
    assert sums[0] == pytest.approx(27 * 0.8, rel=1e-6)       # sum |W e|: the LR fluid alone


def test_native_guide_correction_is_the_torch_correction(ext, monkeypatch):
    shape = (40, 16, 18)
    lb, block, w, s = blocks(shape, seed=11)
    grid = GuideGrid((0.0, 0.0, 0.0), 0.0227, shape, 0.0227, None)
    args = (grid, lb, block, torch.stack([w, s]), 0.3, 125.0, 0.23, 1.0, 1e-4, 500)
    got = guide_solve.guide_correction(*args, coarsening=2)
    monkeypatch.setenv("SPHGRAPH_NATIVE", "0")
    want = guide_solve.guide_correction(*args, coarsening=2)
    assert abs(got.iterations - want.iterations) <= 1 and got.converged and want.converged
    assert got.dv.start == want.dv.start == block.start
    assert torch.allclose(got.dv.values, want.dv.values, rtol=1e-3,
                          atol=1e-4 * float(want.dv.values.abs().max()))
    assert got.occupancy_error == pytest.approx(want.occupancy_error, rel=1e-5)
    assert got.velocity_error == pytest.approx(want.velocity_error, rel=1e-5)
    assert got.max_position_speed == pytest.approx(want.max_position_speed, rel=1e-3)


@pytest.mark.parametrize("count", [0, 1, 2, 3, 1000, 260_000])
def test_native_decoding_is_the_python_decoding_bit_for_bit(ext, count):
    f = torch.randn(count, generator=torch.Generator().manual_seed(count)) * 300.0
    f[: count // 3] = 0.0
    if count > 10:
        f[5:8] = torch.tensor([65504.0, -1e-7, 6e-8])       # float16's largest and subnormals
    text = guide_grid.encode(f)
    want = torch.from_numpy(np.frombuffer(base64.b64decode(text, validate=True),
                                          dtype="<f2").astype(np.float32))
    got = ext.decode_half(text, count)
    assert got.dtype == torch.float32 and torch.equal(got, want)
    assert torch.equal(guide_grid.decode(text, count), want)


@pytest.mark.parametrize("text, count, says", [("AAA", 1, "multiple of 4"),
                                               ("AAAA", 5, "holds 1 values, the grid 5"),
                                               ("AAA*AAAA", 3, "alphabet"),
                                               ("A=AAAAAA", 3, "alphabet")])
def test_malformed_guide_text_is_a_value_error(ext, text, count, says):
    with pytest.raises(ValueError, match=says):
        guide_grid.decode(text, count)


@pytest.mark.parametrize("s", [0.0, 0.3, 0.5, 0.97])
def test_native_hermite_interpolation_is_the_torch_body_bit_for_bit(ext, s):
    shape = (30, 11, 17)
    g = torch.Generator().manual_seed(int(s * 100))
    f0, f1 = torch.rand(4, *shape, generator=g), torch.rand(4, *shape, generator=g)
    r0, r1 = torch.randn(shape, generator=g) * 40, torch.randn(shape, generator=g) * 40
    h = 0.01
    c = [2 * s ** 3 - 3 * s ** 2 + 1, s ** 3 - 2 * s ** 2 + s, -2 * s ** 3 + 3 * s ** 2,
         s ** 3 - s ** 2, h, 1.0 - s, s]
    want = guide_track.hermite_torch(f0, r0, f1, r1, c)
    got = ext.hermite(f0, r0, f1, r1, c)
    assert torch.equal(got, want)
    if 0.0 < s < 1.0:
        assert bool((want[0] == 0).any())          # the clamp at zero occupancy is exercised


def test_the_split_kernels_give_the_same_result_at_any_thread_count(ext):
    """Smoothing, sampling, interpolation and the velocity pass split large grids over torch's
    threads (each output from its own inputs), the deposit its particles in two fixed halves:
    one and two threads agree bit for bit."""
    shape = (90, 40, 44)
    lr, hr, w, s = guide_fields(shape, seed=5)
    grid = GuideGrid((0.0, 0.0, 0.0), 0.0227, shape, 0.0227, None)
    x, _ = particles(20000, seed=9)
    psi = torch.randn(shape, generator=torch.Generator().manual_seed(3))
    c = [0.5, 0.125, 0.5, -0.125, 0.01, 0.5, 0.5]

    def run():
        return (grid.smooth(lr), grid.sample(lr, x), ext.hermite(lr, w, hr, s, c),
                grid.apply_change(lr, x, x, (0, 0, 0))[0],
                grid.deposit(x, torch.ones_like(x), 0.0323),
                ext.guide_velocity(lr, [0, 0, 0], hr, [0, 0, 0], w, s, psi, 1, grid.cell, 0.3,
                                   0.5, guide_grid.PHI_FLOOR, guide_solve.CHI_FULL)[0],
                ext.guide_velocity(lr[:, 5:70], [5, 0, 0], hr[:, 10:80, 5:30], [10, 5, 0], w, s,
                                   psi[::2, ::2, ::2].contiguous(), 2, grid.cell, 0.3, 0.5,
                                   guide_grid.PHI_FLOOR, guide_solve.CHI_FULL)[0],
                *ext.guide_sources(lr, [0, 0, 0], hr, [0, 0, 0], w, 2, 50.0,
                                   guide_solve.A_FLOOR, guide_grid.PHI_FLOOR,
                                   guide_solve.CHI_FULL)[:2])

    n = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = run()
        torch.set_num_threads(2)
        two = run()
    finally:
        torch.set_num_threads(n)
    for a, b in zip(one, two):
        assert torch.equal(a, b)


@pytest.mark.parametrize("count", [0, 1, 2, 3, 4, 1000, 260_001])
def test_native_encoding_is_numpy_and_base64_bit_for_bit(ext, count):
    f = torch.randn(count, generator=torch.Generator().manual_seed(count + 1)) * 300.0
    if count > 20:   # rounding ties, float16's overflow, largest, subnormals, signed zero
        f[:12] = torch.tensor([1.0 + 2 ** -11, 1.0 + 3 * 2 ** -11, 70000.0, -1e6, 65504.0,
                               65519.0, 6e-8, -3e-8, 1e-9, -0.0, 0.0, float("inf")])
    with np.errstate(over="ignore"):          # 70000 and -1e6 overflow to infinities
        want = base64.b64encode(f.numpy().astype("<f2").tobytes()).decode("ascii")
    got = ext.encode_half(f)
    assert got == want
    assert guide_grid.encode(f) == want
    assert torch.equal(guide_grid.decode(got, count), f.half().float())   # the round trip


@pytest.mark.parametrize("cell", [0.0227, 0.05])
def test_native_region_weights_are_the_torch_weights(ext, cell):
    """Overlapping match points of several radii and weights (one of weight 0, one reaching
    beyond the grid) on the obstacle-like grid: W and S as the radius search gives them."""
    grid = GuideGrid((0.0, 0.0, 0.0), cell, (40, 12, 20), cell, None)
    g = torch.Generator().manual_seed(int(cell * 1e4))
    x = torch.rand(60, 3, generator=g) * torch.tensor([40 * cell, 12 * cell, 20 * cell])
    x[0] = torch.tensor([-0.05, 0.1, 0.1])
    radius = 0.05 + torch.rand(60, generator=g) * 0.15
    weight = torch.rand(60, generator=g)
    weight[3] = 0.0
    want = guide_region.region_weights_torch(grid, x, radius, weight)
    got = guide_region.region_weights(grid, x, radius, weight)
    assert got.shape == want.shape == (2, 40, 12, 20)
    assert torch.allclose(got, want, rtol=0, atol=1e-6)
    assert float(want[1].max()) == 1.0 and float((want[0] == 0).float().mean()) > 0.0


@pytest.mark.parametrize("shape", [(30, 11, 17), (4, 2, 6), (2, 2, 2)])   # grids: >= 2 a side
def test_native_frame_decoding_is_the_torch_frame_bit_for_bit(ext, shape, monkeypatch):
    """A guide frame decoded natively (fields and d phi / dt = -div M in one call) against the
    Python decoding and torch.gradient's divergence."""
    from sphgraph.nodes.control.guide_track import guide_message, track_from_guide_messages
    g = torch.Generator().manual_seed(sum(shape))
    scale = torch.tensor([1.0, 3.0, -2.0, 1.5]).view(4, 1, 1, 1)
    fields = torch.rand(4, *shape, generator=g) * scale
    grid = GuideGrid((0.0, 0.0, 0.0), 0.0227, shape, 0.0227, None)
    msgs = [(t, guide_message(t, k, 0.045, grid, fields * (1 + k)))
            for k, t in enumerate([0.0, 0.01])]
    got = track_from_guide_messages(msgs)._frame(1)
    monkeypatch.setenv("SPHGRAPH_NATIVE", "0")
    want = track_from_guide_messages(msgs)._frame(1)
    assert torch.equal(got[0], want[0]) and torch.equal(got[1], want[1])
    assert bool(want[1].abs().max() > 0)


def sparse_fields(shape, lo, hi, seed=0):
    """Fields (4, *shape) zero outside the cells [lo, hi), a -0 at the box's corner."""
    g = torch.Generator().manual_seed(seed)
    f = torch.zeros(4, *shape)
    box = tuple(slice(a, b) for a, b in zip(lo, hi))
    f[(slice(None),) + box] = torch.rand(4, *[b - a for a, b in zip(lo, hi)], generator=g) - 0.3
    f[(1,) + tuple(a for a in lo)] = -0.0
    f[(0,) + tuple(b - 1 for b in hi)] = 2.0
    return f


@pytest.mark.parametrize("native_on", [True, False])
def test_guide_frames_store_their_active_box_and_decode_bit_for_bit(native_on, monkeypatch):
    """A frame stores the box of cells whose float16 value is not +0 (a -0 counts: it is
    kept); decoded natively or in Python it is the float16 rounding of the fields everywhere,
    bit for bit, and its d phi / dt is the whole-grid frame's."""
    from sphgraph.nodes.control.guide_track import active_box, guide_message, \
        track_from_guide_messages
    if not native_on:
        monkeypatch.setenv("SPHGRAPH_NATIVE", "0")
    shape, lo, hi = (20, 9, 13), [3, 0, 5], [17, 6, 12]
    f = sparse_fields(shape, lo, hi)
    assert active_box(f) == (lo, hi)
    grid = GuideGrid((0.0, 0.0, 0.0), 0.0227, shape, 0.0227, None)
    m = guide_message(0.0, 0, 0.045, grid, f)
    assert m["box"] == [lo, hi]
    whole = dict(m)                          # an earlier file's message: the whole grid
    del whole["box"]
    whole["phi"], whole["momentum"] = guide_grid.encode(f[0]), guide_grid.encode(f[1:])
    assert len(m["phi"]) < len(whole["phi"]) / 2
    boxed, full = (track_from_guide_messages([(0.0, x)])._frame(0) for x in (m, whole))
    rounded = f.to(torch.float16).float()
    assert torch.equal(boxed[0].view(torch.int32), rounded.view(torch.int32))
    assert torch.equal(full[0].view(torch.int32), rounded.view(torch.int32))
    assert torch.equal(boxed[1], full[1])


def test_an_empty_frame_and_a_bad_box(monkeypatch):
    from sphgraph.nodes.control.guide_track import active_box, guide_message, \
        track_from_guide_messages
    shape = (6, 5, 4)
    grid = GuideGrid((0.0, 0.0, 0.0), 0.0227, shape, 0.0227, None)
    zero = torch.zeros(4, *shape)
    assert active_box(zero) == ([0, 0, 0], [0, 0, 0])
    m = guide_message(0.0, 0, 0.045, grid, zero)
    assert m["phi"] == "" and m["momentum"] == ""
    f, rate = track_from_guide_messages([(0.0, m)])._frame(0)
    assert torch.equal(f, zero) and torch.equal(rate, torch.zeros(shape))
    for bad in ([[0, 0, 0], [7, 5, 4]], [[2, 0, 0], [1, 5, 4]], [[0, 0], [1, 1]], "x"):
        with pytest.raises(ValueError, match="guide frame 0 .*malformed"):
            track_from_guide_messages([(0.0, {**m, "box": bad})])._frame(0)


@pytest.mark.parametrize("case", ["blob", "negative_zero", "corner", "none", "full", "thin"])
def test_native_pack_active_is_the_box_and_the_packing(ext, case):
    """The /guide record's box and bytes in one native pass: the same box as active_box (a
    cell held where some field is not +0 in float16, a -0 kept, values below float16's
    smallest subnormal dropped) and the same bytes as pack_half over it."""
    g = torch.Generator().manual_seed(len(case))
    f = torch.zeros(4, 13, 9, 11)
    if case == "blob":
        f[:, 3:8, 2:6, 4:10] = torch.randn(4, 5, 4, 6, generator=g)
        f[0, 9, 1, 2] = 1e-9                        # rounds to +0 in float16: not held
    elif case == "negative_zero":
        f[2, 5, 7, 1] = -0.0                        # -0's bits are not 0: held
        f[1, 2, 3, 4] = 3.0
    elif case == "corner":
        f[3, 12, 8, 10] = 70000.0                   # beyond float16: inf
    elif case == "full":
        f = torch.randn(4, 13, 9, 11, generator=g)
    elif case == "thin":
        f = torch.zeros(4, 1, 9, 1)
        f[0, 0, 4, 0] = 0.5
    lo, hi, packed = ext.pack_active(f)
    want_lo, want_hi = guide_track.active_box(f)
    assert (lo, hi) == (want_lo, want_hi)
    block = f[:, lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]
    with np.errstate(over="ignore"):
        assert packed == guide_track.pack_half(block)
    if case == "none":
        assert (lo, hi, packed) == ([0, 0, 0], [0, 0, 0], b"")
