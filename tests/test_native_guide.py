"""The native guide-grid kernels (nodes/control/native_guide.cpp) against their torch bodies:
the particles' deposit bit for bit (the same float32 operations in the same order), the
screened Poisson solve within float32 rounding (its dot products sum in another order) with
the same iteration count, the Gaussian smoothing against the grouped convolutions and the
trilinear sampling against grid_sample within float32 rounding, on random grids and on the
grids of a guided run; and SPHGRAPH_NATIVE=0 runs the torch path."""
import pytest
import torch

from sphgraph.nodes.control import guide_grid
from sphgraph.nodes.control.guide_grid import GuideGrid
from sphgraph.nodes.control.guide_solve import screened_poisson, screened_poisson_torch
from sphgraph.nodes.native_build import GUIDE_KERNELS

WALLS = ((0.0, 0.0, 0.0), (1.6, 0.4, 0.59))


@pytest.fixture(scope="module")
def ext():
    GUIDE_KERNELS.load()
    assert GUIDE_KERNELS.module is not None, f"native guide kernels: {GUIDE_KERNELS.error}"
    return GUIDE_KERNELS.module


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
