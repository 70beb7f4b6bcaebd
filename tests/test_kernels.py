"""Kernels against their analytic integrals (Mueller et al. 2003), by radial quadrature."""
import math

import pytest
import torch

from sphgraph.nodes.kernels import poly6, poly6_zero, spiky_grad, viscosity_laplacian


def radial_integral(f, h, n=200_001):
    r = torch.linspace(0.0, h, n, dtype=torch.float64)
    return float(torch.trapezoid(4 * math.pi * r * r * f(r), r))


@pytest.mark.parametrize("h", [0.01, 0.5, 2.0])
def test_poly6_integrates_to_one(h):
    assert radial_integral(lambda r: poly6(r * r, h), h) == pytest.approx(1.0, rel=1e-6)


@pytest.mark.parametrize("h", [0.01, 1.0])
def test_spiky_is_normalised(h):
    # W_spiky = 15/(pi h^6) (h - r)^3 integrates to 1; its gradient magnitude is 45/(pi h^6)(h-r)^2
    r = torch.linspace(1e-9, h, 100_001, dtype=torch.float64)
    dx = torch.stack([r, torch.zeros_like(r), torch.zeros_like(r)], -1)
    g = spiky_grad(dx, r, h)[:, 0]
    # W(r) = int_r^h -dW/dr' dr'  => W(0) = int_0^h |g| dr = 15 / (pi h^3)
    assert float(torch.trapezoid(-g, r)) == pytest.approx(15 / (math.pi * h ** 3), rel=1e-6)
    w = 15 / (math.pi * h ** 6) * (h - r) ** 3
    assert float(torch.trapezoid(4 * math.pi * r * r * w, r)) == pytest.approx(1.0, rel=1e-6)


def test_viscosity_laplacian_flux():
    # lap W_visc = 45/(pi h^6)(h - r) integrates over the ball to 15 / h^2
    h = 0.3
    got = radial_integral(lambda r: viscosity_laplacian(r, h), h)
    assert got == pytest.approx(4 * math.pi * 45 / (math.pi * h ** 6) * (h ** 4 / 12), rel=1e-6)
    assert float(viscosity_laplacian(torch.tensor([h, 2 * h]), h).abs().max()) == 0.0


def test_kernels_vanish_outside_support_and_poly6_zero():
    h = 0.1
    r2 = torch.tensor([h * h, (1.5 * h) ** 2], dtype=torch.float64)
    assert torch.all(poly6(r2, h) == 0)
    assert float(poly6(torch.zeros(1, dtype=torch.float64), h)) == pytest.approx(poly6_zero(h))


def test_gradient_is_antisymmetric_and_points_inward():
    torch.manual_seed(0)
    h = 0.2
    dx = (torch.rand(500, 3, dtype=torch.float64) - 0.5) * 0.3
    r = dx.norm(dim=-1)
    g1, g2 = spiky_grad(dx, r, h), spiky_grad(-dx, r, h)
    assert torch.allclose(g1, -g2)
    inside = r < h
    # W decreases with r: the gradient at x_i - x_j points from i towards j
    assert torch.all((g1[inside] * dx[inside]).sum(-1) < 0)
    assert torch.all(g1[~inside] == 0)


def test_gradient_matches_finite_difference_of_spiky():
    h = 0.1
    w = lambda r: 15 / (math.pi * h ** 6) * (h - r).clamp_min(0) ** 3
    r0 = torch.tensor([0.03], dtype=torch.float64)
    eps = 1e-7
    fd = (w(r0 + eps) - w(r0 - eps)) / (2 * eps)
    dx = torch.tensor([[0.03, 0.0, 0.0]], dtype=torch.float64)
    assert float(spiky_grad(dx, r0, h)[0, 0]) == pytest.approx(float(fd), rel=1e-6)


@pytest.mark.parametrize("h", [0.02, 1.0])
def test_the_pair_passes_use_these_kernels(h):
    """The per-block bodies of the hot path (density summation, the spiky gradient of the
    pressure and viscosity passes, the Laplacian viscosity) are the kernels tested above, with
    the constants of nodes/kernels.py; nodes/native_pairs.py hands the C++ the same constants."""
    from sphgraph.nodes import forces, native_pairs
    from sphgraph.nodes.density import POLY6
    from sphgraph.nodes.kernels import spiky_grad_scale

    r = torch.linspace(0.0, 1.2 * h, 1001, dtype=torch.float64)
    m = 0.37
    got = POLY6.torch(r, h, m * 315.0 / (64.0 * math.pi * h ** 9))
    assert torch.allclose(got, m * poly6(r * r, h), rtol=1e-12, atol=0.0)
    want = -45.0 / (math.pi * h ** 6) * (h - r).clamp_min(0) ** 2 / r.clamp_min(1e-12 * h)
    assert torch.allclose(forces._spiky(r, h), want, rtol=1e-12, atol=0.0)
    assert torch.allclose(spiky_grad_scale(r, h), want, rtol=1e-12, atol=0.0)
    assert native_pairs._spiky_consts(h) == (h, -45.0 / (math.pi * h ** 6), 1e-12 * h, False)
    lap = 45.0 / (math.pi * h ** 6) * (h - r).clamp_min(0)
    assert torch.allclose(viscosity_laplacian(r, h), lap, rtol=1e-12, atol=0.0)


def test_normalised_spiky_gradient_is_exact_for_a_linear_field_on_the_lattice():
    # sum_j V (f_j - f_i) K grad W_ij with V = m / rho0 (the mass rule) over a particle's cubic
    # lattice: the gradient of f = a . x, for any a, at h = 2, 2.5 and 3 spacings
    from sphgraph.nodes.kernels import poly6, spiky_grad_scale, spiky_gradient_normalisation
    for factor in (2.0, 2.5, 3.0):
        d, h = 0.01, factor * 0.01
        k = math.ceil(factor)
        ax = torch.arange(-k, k + 1, dtype=torch.float64) * d
        x = torch.stack(torch.meshgrid(ax, ax, ax, indexing="ij"), -1).reshape(-1, 3)
        r = x.norm(dim=-1)
        volume = 1.0 / float(poly6(r * r, h).sum())
        a = torch.tensor([0.3, -1.7, 2.2], dtype=torch.float64)
        f = x @ a                                   # f_i = 0 at the particle (the origin)
        dx = -x                                     # x_i - x_j
        grad_w = dx * spiky_grad_scale(r, h).unsqueeze(-1)
        raw = (volume * f.unsqueeze(-1) * grad_w).sum(0)
        norm = spiky_gradient_normalisation(d, h)
        assert (raw * norm).tolist() == pytest.approx(a.tolist(), rel=1e-12)
        assert norm > 1.0                           # the bare spiky gradient is weak


def test_pressure_force_of_a_hydrostatic_field_holds_a_lattice_column():
    # interior of a lattice block, p = rho0 g (H - y): the pressure acceleration is +g exactly
    from sphgraph.nodes.density import summation_density
    from sphgraph.nodes.forces import pressure_acceleration
    from tests.helpers import fluid_box, neighbours
    p = fluid_box((0, 0, 0), (0.12, 0.12, 0.12), 0.01)
    nb = neighbours(p)
    rho = summation_density(p, nb, None)
    pressure = 1000.0 * 9.81 * (0.12 - p.x[:, 1].double()).float()
    a = pressure_acceleration(p, nb, None, rho, pressure)
    inner = ((p.x > 0.02 + 1e-6) & (p.x < 0.10 - 1e-6)).all(-1)
    assert int(inner.sum()) >= 216
    assert a[inner, 1].double().mean().item() == pytest.approx(9.81, rel=1e-4)
    assert float(a[inner][:, [0, 2]].abs().max()) < 1e-3
