"""The native match-point kernels (nodes/control/native_match.cpp) against their torch bodies,
bit for bit (the same float64 products, summed from zero in pair order): the samples' sums,
the correction's block sums and the spread of the multipliers, on random clouds with
overlapping match points, empty ones and radii of their own; the conjugate-gradient loop
against the tensor loop to float64 rounding (its dot products sum in another order), with the
same iterations; the whole minimum-norm correction with and without them; their argument
checks; and SPHGRAPH_NATIVE=0 runs the torch path."""
import pytest
import torch

from sphgraph.nodes.control import correction, sampling
from sphgraph.nodes.control.correction import block_sums, block_sums_torch, min_norm_correction, \
    spread, spread_torch
from sphgraph.nodes.control.points import make_points
from sphgraph.nodes.control.sampling import point_pairs, sample, sample_sums, sample_sums_torch
from sphgraph.nodes.native_build import MATCH_KERNELS
from tests.helpers import built


@pytest.fixture(scope="module")
def ext():
    return built(MATCH_KERNELS)


def cloud(n, k, seed, dtype=torch.float32):
    """n particles in a 0.1 m box, k match points of radii 1-3 cm, some outside the cloud
    (no particle in range), their spheres overlapping."""
    g = torch.Generator().manual_seed(seed)
    x = (torch.rand(n, 3, generator=g) * 0.1).to(dtype)
    v = torch.randn(n, 3, generator=g).to(dtype)
    centres = torch.rand(k, 3, generator=g) * 0.12 - 0.01
    centres[0] = torch.tensor([0.5, 0.5, 0.5])           # empty: far from every particle
    radius = 0.01 + 0.02 * torch.rand(k, generator=g)
    pts = make_points(centres, 0.02, 1.0, "cpu")
    pts = type(pts)(pts.x, radius, pts.weight, pts.sigma_factor, pts.advect)
    return x, v, point_pairs(pts.x, pts.radius, pts.sigma, x), pts


CASES = [(3000, 27, 0), (800, 64, 1), (5000, 5, 2), (50, 3, 3)]


@pytest.mark.parametrize("n,k,seed", CASES)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_sample_sums_are_the_torch_sums_bit_for_bit(ext, n, k, seed, dtype):
    x, v, pp, _ = cloud(n, k, seed, dtype)
    assert pp.k.numel() > 0 and int(pp.offsets[1] - pp.offsets[0]) == 0   # point 0 is empty
    want, got = sample_sums_torch(pp, v), sample_sums(pp, v)
    assert got.dtype == torch.float64 and got.shape == (k, 11)
    assert torch.equal(got, want)
    # and the offsets bound each point's run of pairs
    counts = torch.bincount(pp.k, minlength=k)
    assert torch.equal(pp.offsets.diff(), counts)


@pytest.mark.parametrize("n,k,seed", CASES)
def test_block_sums_and_spread_are_the_torch_bodies_bit_for_bit(ext, n, k, seed):
    x, v, pp, _ = cloud(n, k, seed)
    assert torch.equal(block_sums(pp), block_sums_torch(pp))
    y = torch.randn(k, 6, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    assert torch.equal(spread(pp, y), spread_torch(pp, y))
    # a multiplier of one point moves only the particles in its sphere
    y1 = torch.zeros(k, 6, dtype=torch.float64)
    y1[1, 0] = 1.0
    moved = spread(pp, y1).abs().sum(-1) > 0
    inside = torch.zeros(n, dtype=torch.bool)
    inside[pp.p[pp.k == 1]] = True
    assert torch.equal(moved, inside)


def test_the_whole_correction_is_the_torch_correction(ext, monkeypatch):
    x, v, pp, pts = cloud(4000, 40, 7)
    goal = torch.randn(40, 6, generator=torch.Generator().manual_seed(8), dtype=torch.float64)

    def run():
        s = sample(pp, v)
        return s, min_norm_correction(pp, s.sum_g, 0.1 * goal[:, :3] - s.d1,
                                      0.001 * goal[:, 3:] - s.d2, ~s.sparse, pts.radius,
                                      1e-7, 30)

    s_native, native = run()
    monkeypatch.setenv("SPHGRAPH_NATIVE", "0")
    assert sampling.native_kernels(pp) is None
    s_torch, torch_ = run()
    for a, b in zip((s_native.d1, s_native.d2, s_native.sum_g, s_native.max_g, s_native.count,
                     s_native.centroid, s_native.sparse),
                    (s_torch.d1, s_torch.d2, s_torch.sum_g, s_torch.max_g, s_torch.count,
                     s_torch.centroid, s_torch.sparse)):
        assert torch.equal(a, b)
    assert native.iterations == torch_.iterations > 1          # the points overlap: CG iterates
    # the CG's dot products are summed in another order: float64 rounding apart
    scale = float(torch_.dv.abs().max())
    assert torch.allclose(native.dv, torch_.dv, rtol=0, atol=1e-10 * scale)
    assert native.residual_d1 == pytest.approx(torch_.residual_d1, rel=1e-6, abs=1e-10)
    assert native.residual_d2 == pytest.approx(torch_.residual_d2, rel=1e-6, abs=1e-10)
    assert native.converged == torch_.converged


@pytest.mark.parametrize("tolerance,iterations", [(1e-7, 30), (1e-12, 4), (1e-3, 30)])
def test_the_native_cg_is_the_torch_loop(ext, tolerance, iterations):
    """min_norm_cg against the tensor loop it replaces (correction._cg_torch) on the same
    blocks and right-hand side: the same iterations and stopping reason, the multipliers to
    float64 rounding; converged, stopped by max_iterations, and a loose tolerance."""
    x, v, pp, pts = cloud(3000, 30, 11)
    s = sample(pp, v)
    act = (~s.sparse).double().unsqueeze(-1)
    g = torch.randn(30, 6, generator=torch.Generator().manual_seed(12), dtype=torch.float64)
    sg = s.sum_g.unsqueeze(-1)
    b = act * sg * g * torch.tensor([0.1, 0.1, 0.1, 1e-3, 1e-3, 1e-3], dtype=torch.float64)
    scale = torch.cat([sg.expand(30, 3), sg * pts.radius.double().unsqueeze(-1).expand(30, 3)],
                      -1).clamp_min(1e-300)
    pinv = correction.block_inverses(pp, pts.radius)
    want = correction._cg_torch(pp, b, act, scale, pinv, tolerance, iterations)
    y, it, r1, r2 = ext.min_norm_cg(pp.offsets, pp.k, pp.p, pp.r, pp.g, pinv.contiguous(), b,
                                    act.reshape(-1).contiguous(), scale, pp.particles,
                                    tolerance, iterations)
    got = correction.spread(pp, act * y)
    assert it == want.iterations and it >= 1
    assert torch.allclose(got, want.dv, rtol=0, atol=1e-10 * float(want.dv.abs().max()))
    # a residual left near rounding level (converged far below the tolerance) is noise there
    assert (r1, r2) == pytest.approx((want.residual_d1, want.residual_d2), rel=1e-6,
                                     abs=1e-3 * tolerance)
    assert (max(r1, r2) <= tolerance) == want.converged


def test_no_pairs_and_no_points(ext):
    x = torch.rand(100, 3)
    pts = make_points([[5.0, 5.0, 5.0]], 0.02, 1.0, "cpu")
    pp = point_pairs(pts.x, pts.radius, pts.sigma, x)
    assert pp.k.numel() == 0
    v = torch.ones(100, 3)
    assert torch.equal(sample_sums(pp, v), sample_sums_torch(pp, v))
    s = sample(pp, v)
    assert bool(s.sparse[0]) and int(s.count[0]) == 0
    dv = spread(pp, torch.ones(1, 6, dtype=torch.float64))
    assert torch.equal(dv, torch.zeros(100, 3, dtype=torch.float64))


def test_the_kernels_check_their_arguments(ext):
    x, v, pp, _ = cloud(500, 6, 4)
    bad = pp.offsets.clone()
    bad[-1] += 1
    with pytest.raises(RuntimeError, match="offsets must run"):
        ext.sample_sums(bad, pp.k, pp.p, pp.r, pp.g, v)
    p_bad = pp.p.clone()
    p_bad[0] = 500
    with pytest.raises(RuntimeError, match="out of range"):
        ext.spread(pp.offsets, pp.k, p_bad, pp.r, pp.g, torch.zeros(6, 6, dtype=torch.float64),
                   500)
    with pytest.raises(RuntimeError, match="y: contiguous float64"):
        ext.spread(pp.offsets, pp.k, pp.p, pp.r, pp.g, torch.zeros(5, 6, dtype=torch.float64),
                   500)
    shuffled = pp.k.flip(0).contiguous()          # pairs not sorted by point
    with pytest.raises(RuntimeError, match="sorted by match point"):
        ext.block_sums(pp.offsets, shuffled, pp.p, pp.r, pp.g)
    with pytest.raises(RuntimeError, match="r: float64"):
        ext.block_sums(pp.offsets, pp.k, pp.p, pp.r.float(), pp.g)


def test_native_off_runs_the_torch_path(monkeypatch):
    x, v, pp, _ = cloud(300, 4, 5)
    monkeypatch.setenv("SPHGRAPH_NATIVE", "0")
    assert sampling.native_kernels(pp) is None and correction.native_kernels(pp) is None
    assert torch.equal(sample_sums(pp, v), sample_sums_torch(pp, v))


def test_a_non_contiguous_v_and_a_float32_y_give_the_torch_results(ext):
    x, v, pp, _ = cloud(2000, 12, 6)
    vt = torch.randn(3, 2000, generator=torch.Generator().manual_seed(9))
    assert not vt.t().is_contiguous()
    assert torch.equal(sample_sums(pp, vt.t()), sample_sums_torch(pp, vt.t()))
    y = torch.randn(12, 6, generator=torch.Generator().manual_seed(10))      # float32
    assert torch.equal(spread(pp, y), spread_torch(pp, y))


def test_the_pairs_come_sorted_by_point(ext):
    """The offsets bound each point's run only because the search's pairs are sorted by
    query: check the contract the kernels rely on."""
    for n, k, seed in CASES:
        _, _, pp, _ = cloud(n, k, seed)
        assert bool((pp.k[1:] >= pp.k[:-1]).all())
