"""The Triton pair kernels (nodes/triton_pairs.py) in Triton's interpreter, on CPU tensors,
against the torch path: the summation density's fluid and wall sums on random rows and on a
settled dam-break block in its tank (float32 rounding apart: the sums run in another order),
and the density node through them (SPHGRAPH_TRITON=interpret). CI installs Triton (the extra
``triton``); where it is missing these tests fail rather than pass unseen."""
import importlib.util

import pytest
import torch

from sphgraph.nodes import triton_pairs
from sphgraph.nodes.density import summation_density
from sphgraph.nodes.kernels import poly6_coefficient
from tests.helpers import fluid_box, neighbours, tank


@pytest.fixture
def interpret(monkeypatch):
    # the extra `triton`: a missing install fails here (not imported: Triton must first be
    # imported with TRITON_INTERPRET=1, which nodes/triton_pairs sets)
    assert importlib.util.find_spec("triton") is not None, "Triton is not installed"
    monkeypatch.setenv("SPHGRAPH_TRITON", "interpret")
    assert triton_pairs.enabled(torch.device("cpu"))


@pytest.mark.parametrize("rows, longest", [(1, 0), (7, 3), (200, 90)])
def test_poly6_rows_are_the_segmented_sum(interpret, rows, longest):
    g = torch.Generator().manual_seed(rows)
    count = torch.randint(0, longest + 1, (rows,), generator=g)
    offsets = torch.cat([torch.zeros(1, dtype=torch.int64), count.cumsum(0)])
    r = torch.rand(int(offsets[-1]), generator=g) * 0.012
    h, c = 0.01, 3.7
    want = torch.zeros(rows).index_add_(
        0, torch.repeat_interleave(torch.arange(rows), count),
        (h * h - r * r).clamp_min(0.0) ** 3 * c)
    got = triton_pairs.poly6_row_sums(offsets, r, h, c)
    assert torch.allclose(got, want, rtol=1e-5, atol=1e-6 * float(want.abs().max() + 1e-30))


def test_the_density_of_a_block_in_its_tank_is_the_torch_density(interpret, monkeypatch):
    p = fluid_box((0.0, 0.0, 0.0), (0.06, 0.05, 0.04), 0.01)
    walls = tank(p, (0.0, 0.0, 0.0), (0.1, 0.1, 0.1))
    nb = neighbours(p, walls)
    assert nb.bi.numel() > 0
    got = summation_density(p, nb, walls)
    monkeypatch.setenv("SPHGRAPH_TRITON", "0")
    want = summation_density(p, nb, walls)
    assert torch.allclose(got, want, rtol=1e-5)
    # and it is the density: rho0 where a particle's neighbourhood is full (fluid and walls),
    # by the emitters' mass rule, less at the free surface
    assert float(want.max()) == pytest.approx(p.rest_density, rel=0.05)
    assert float(want.min()) < 0.8 * p.rest_density


def test_wall_rows_weigh_each_sample_by_its_psi(interpret):
    offsets = torch.tensor([0, 2, 2, 5])
    r = torch.tensor([0.0, 0.005, 0.002, 0.02, 0.009])
    bj = torch.tensor([1, 0, 2, 2, 1])
    psi = torch.tensor([2.0, 3.0, 5.0])
    h = 0.01
    c = poly6_coefficient(h)
    w = (h * h - r * r).clamp_min(0.0) ** 3 * psi[bj] * c
    want = torch.stack([w[:2].sum(), torch.tensor(0.0), w[2:].sum()])
    got = triton_pairs.wall_poly6_row_sums(offsets, r, bj, psi, h, c)
    assert torch.allclose(got, want, rtol=1e-5)


def test_off_by_default_and_on_the_cpu(monkeypatch):
    monkeypatch.delenv("SPHGRAPH_TRITON", raising=False)
    assert not triton_pairs.enabled(torch.device("cpu"))
    monkeypatch.setenv("SPHGRAPH_TRITON", "1")        # the CUDA path only
    assert not triton_pairs.enabled(torch.device("cpu"))


@pytest.mark.parametrize("walls", [False, True])
def test_the_pressure_acceleration_is_the_torch_one(interpret, monkeypatch, walls):
    """The fluid pairs' pressure term through Triton (the walls' terms stay torch), on a block
    with a pressure that varies from particle to particle."""
    from sphgraph.nodes.forces import pressure_acceleration
    p = fluid_box((0.0, 0.0, 0.0), (0.06, 0.05, 0.04), 0.01)
    b = tank(p, (0.0, 0.0, 0.0), (0.1, 0.1, 0.1)) if walls else None
    nb = neighbours(p, b)
    monkeypatch.setenv("SPHGRAPH_TRITON", "0")
    rho = summation_density(p, nb, b)
    pressure = 1e3 * (1.0 + p.x[:, 1] * 7.0 + torch.sin(40.0 * p.x[:, 0]))
    want = pressure_acceleration(p, nb, b, rho, pressure)
    monkeypatch.setenv("SPHGRAPH_TRITON", "interpret")
    got = pressure_acceleration(p, nb, b, rho, pressure)
    scale = float(want.norm(dim=-1).max())
    assert scale > 0 and float((got - want).norm(dim=-1).max()) <= 1e-5 * scale


@pytest.mark.parametrize("walls", [False, True])
def test_the_continuity_density_rate_is_the_torch_one(interpret, monkeypatch, walls):
    """DFSPH's density rate by the continuity equation (fluid pairs, and the wall samples at
    rest) through Triton, on a block moving with a velocity that varies from particle to
    particle."""
    from dataclasses import replace

    from sphgraph.nodes.dfsph import PairGradients
    p = fluid_box((0.0, 0.0, 0.0), (0.06, 0.05, 0.04), 0.01)
    g = torch.Generator().manual_seed(3)
    p = replace(p, v=torch.randn(p.n, 3, generator=g))
    b = tank(p, (0.0, 0.0, 0.0), (0.1, 0.1, 0.1)) if walls else None
    nb = neighbours(p, b)
    assert (nb.bi.numel() > 0) == walls
    monkeypatch.setenv("SPHGRAPH_TRITON", "0")
    grads = PairGradients(p, nb, b)
    want = grads.density_rate(p.v)
    monkeypatch.setenv("SPHGRAPH_TRITON", "interpret")
    got = grads.density_rate(p.v)
    scale = float(want.abs().max())
    assert scale > 0 and float((got - want).abs().max()) <= 1e-5 * scale
    if walls:      # the wall term is there: without it the rate differs
        wall_only = grads.density_rate(p.v) - triton_pairs.continuity_row_sums(
            nb.rows.offsets, nb.j, nb.dx, grads.cp, p.v.t().contiguous())
        assert float(wall_only.abs().max()) > 1e-3 * scale


def test_a_dfsph_step_through_triton_is_the_torch_step(interpret, monkeypatch):
    """The whole DFSPH step (its divergence and density solves evaluate the continuity rate
    and the fluid pressure through Triton) against the torch path, on a compressed block."""
    from dataclasses import replace

    from sphgraph.nodes.dfsph import DfsphSolver
    from tests.helpers import ctx
    p = fluid_box((0.02, 0.0, 0.02), (0.06, 0.05, 0.06), 0.01)
    centre = p.x.mean(0)
    p = replace(p, x=centre + 0.97 * (p.x - centre), v=0.1 * torch.ones(p.n, 3))
    b = tank(p, (0.0, 0.0, 0.0), (0.1, 0.1, 0.1))
    nb = neighbours(p, b)
    out = {}
    for flag in ("0", "interpret"):
        monkeypatch.setenv("SPHGRAPH_TRITON", flag)
        node = DfsphSolver("solver", DfsphSolver.Params(eta=1e-4))
        c = ctx()
        node.setup(c)
        rho = summation_density(p, nb, b)
        res = node.run(c, p, nb, rho, [torch.zeros_like(p.x)], boundary=b)
        out[flag] = (res["accel"], node.stats.last["iterations"])
    (want, k_torch), (got, k_triton) = out["0"], out["interpret"]
    assert k_torch == k_triton and k_torch >= 2
    scale = float(want.norm(dim=-1).max())
    assert scale > 0 and float((got - want).norm(dim=-1).max()) <= 1e-4 * scale
