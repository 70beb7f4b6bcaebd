"""DFSPH (nodes/dfsph.py) against analytic references: the continuity equation is the exact
time derivative of the summation density, alpha of a full neighbourhood is the prototype's, the
divergence-free solver removes a compression and leaves a divergence-free flow alone, and one
constant-density step predicts the summation density it ends with. The hydrostatic tank, the
tolerance and the swapped dam break are in tests/test_solvers.py (INCOMPRESSIBLE, SWAPPED)."""
from dataclasses import replace

import pytest
import torch

from sphgraph.nodes.density import summation_density
from sphgraph.nodes.dfsph import DfsphSolver, PairGradients, density_rate, dfsph_alpha, \
    prototype_denominator
from sphgraph.nodes.dfsph_jacobi import Best, solve_density, solve_divergence
from sphgraph.nodes.solvers import density_errors
from sphgraph.runtime.bench.common import GRAPHS, scene
from sphgraph.runtime.session import prepare, run_graph
from tests.helpers import ctx, fluid_box, neighbours, tank

S = 0.01


def block_in_tank(n=8, floor=True):
    """An n^3 lattice block; with ``floor`` standing on the floor of a larger tank, else in the
    middle of it (no wall within the kernel support)."""
    lift = 0.0 if floor else 3 * S
    p = fluid_box((0.05, lift, 0.05), (0.05 + n * S, lift + n * S, 0.05 + n * S), S)
    b = tank(p, (0, 0, 0), (0.1 + n * S, 0.1 + n * S, 0.1 + n * S))
    return p, b


def interior(p, lo, hi, margin):
    x = p.x
    lo = torch.tensor(lo) + margin
    hi = torch.tensor(hi) - margin
    return ((x > lo) & (x < hi)).all(-1)


def compression(p, c):
    """v = -c (x - centre): div v = -3c, so Drho/Dt = 3 c rho."""
    centre = p.x.mean(0)
    return -c * (p.x - centre)


def test_continuity_is_the_time_derivative_of_the_summation_density():
    p, b = block_in_tank()
    p = replace(p, x=p.x.double(), v=torch.randn(p.n, 3, dtype=torch.float64,
                                                  generator=torch.Generator().manual_seed(1)))
    b = replace(b, x=b.x.double(), psi=b.psi.double())
    nb = neighbours(p, b)
    eps = 1e-6
    plus = summation_density(p, nb, b, x=p.x + eps * p.v)
    minus = summation_density(p, nb, b, x=p.x - eps * p.v)
    fd = (plus - minus) / (2 * eps)
    rate = density_rate(p, nb, b, p.v)
    # every particle, walls and free surface included
    assert torch.allclose(rate, fd, rtol=1e-5, atol=1e-6 * float(fd.abs().max()))


def test_continuity_of_a_uniform_compression_is_three_c_rho():
    p, b = block_in_tank(floor=False)
    nb = neighbours(p, b)
    c = 2.0
    rate = density_rate(p, nb, b, compression(p, c))
    inner = interior(p, (0.05, 3 * S, 0.05), (0.13, 11 * S, 0.13), 2 * S + 1e-6)
    assert int(inner.sum()) >= 27
    # the continuum value; the lattice's discrete sum_j m dx (x) gradW_ij is -rho I to within
    # 5.5 % at h = 2 d (the poly6 gradient's discrete first moment)
    assert rate[inner].mean().item() == pytest.approx(3 * c * p.rest_density, rel=0.07)
    assert float(rate[inner].std() / rate[inner].mean()) < 1e-4


def test_alpha_of_a_full_neighbourhood_is_the_prototype_particle():
    p, b = block_in_tank()
    nb = neighbours(p, b)
    rho = summation_density(p, nb, b)
    alpha = dfsph_alpha(p, nb, b, rho)
    full = rho / prototype_denominator(p.spacing, p.support, p.mass)
    inner = interior(p, (0.05, 0.0, 0.05), (0.13, 0.08, 0.13), 2 * S + 1e-6)
    assert torch.allclose(alpha[inner], full[inner], rtol=1e-4)
    # on the floor the walls complete the lattice (the gradient sums vanish) but do not move:
    # fewer terms in the denominator, a larger alpha
    floor = interior(p, (0.05, -1.0, 0.05), (0.13, 1.0, 0.13), 2 * S + 1e-6) & (p.x[:, 1] < S)
    assert int(floor.sum()) >= 16
    assert bool((alpha[floor] > 1.2 * full[floor]).all())
    # an isolated particle: alpha is bounded by the floor, finite
    lone = fluid_box((0.3, 0.3, 0.3), (0.3 + S, 0.3 + S, 0.3 + S), S)
    nb1 = neighbours(lone)
    a1 = dfsph_alpha(lone, nb1, None, summation_density(lone, nb1, None))
    assert torch.isfinite(a1).all() and float(a1.max()) > 0


def test_divergence_solver_removes_a_compression():
    p, b = block_in_tank()
    p = replace(p, v=compression(p, 5.0))      # dt Drho/Dt / rho0 = 3 c dt = 3 % at dt = 2 ms
    nb = neighbours(p, b)
    rho = summation_density(p, nb, b)
    grads = PairGradients(p, nb, b)
    alpha = grads.alpha(rho)
    dt = 2e-3
    v, k, before, after = solve_divergence(p, rho, grads, alpha, dt, eta_v=1e-3,
                                           max_iterations=200, omega=0.5)
    assert 0.5 * 3 * 5.0 * dt < before[0] < 1.1 * 3 * 5.0 * dt  # (the surface is less dense)
    assert 1 <= k < 200 and after[0] < 1e-3
    rate = density_rate(p, nb, b, v)
    assert float(rate.clamp_min(0).mean()) < 0.05 * float(density_rate(p, nb, b, p.v).mean())
    # a projection: the compressive motion is removed, it is not turned into another one
    assert float((v * v).sum()) < 0.5 * float((p.v * p.v).sum())
    # and the iteration is independent of the step (kappa_v scales as 1/dt)
    v2, k2, _, _ = solve_divergence(p, rho, grads, alpha, 4e-3, eta_v=2e-3,
                                    max_iterations=200, omega=0.5)
    assert k2 == k and torch.allclose(v2, v, rtol=1e-3, atol=1e-5)


def test_divergence_solver_leaves_a_translation_alone():
    p, b = block_in_tank(floor=False)
    p = replace(p, v=torch.tensor([0.3, -0.2, 0.1]).expand(p.n, 3).clone())
    nb = neighbours(p, b)
    rho = summation_density(p, nb, b)
    grads = PairGradients(p, nb, b)
    v, k, before, _ = solve_divergence(p, rho, grads, grads.alpha(rho), 2e-3,
                                       eta_v=1e-3, max_iterations=50, omega=0.5)
    assert before[0] < 1e-6 and k == 0 and torch.equal(v, p.v)


def test_one_density_step_predicts_the_summation_density_it_ends_with():
    """A block compressed by 2 % per axis (about 6 % in density inside) in zero gravity: one step of
    the constant-density solver brings the summation density at x + dt v* back to rho0 (the
    first-order prediction it iterates on agrees with the real density)."""
    p, b = block_in_tank(floor=False)
    centre = p.x.mean(0)
    p = replace(p, x=centre + 0.98 * (p.x - centre))
    nb = neighbours(p, b)
    rho = summation_density(p, nb, b)
    rho0 = p.rest_density
    start = float(((rho - rho0).clamp_min(0) / rho0).mean())
    assert start > 0.025
    grads = PairGradients(p, nb, b)
    alpha = grads.alpha(rho)
    dt = 2e-3
    zero = torch.zeros_like(p.x)
    v, kappa, k, (mean, mx) = solve_density(p, rho, grads, alpha, dt, p.v, zero,
                                            eta=1e-3, min_iterations=1, max_iterations=300,
                                            omega=0.5)
    assert k < 300 and mean < 1e-3 and mx >= mean
    assert bool((kappa >= 0).all()) and float(kappa.max()) > 0
    x1 = p.x + dt * v
    p1 = replace(p, x=x1)
    rho1 = summation_density(p1, neighbours(p1, b), b)
    end = float(((rho1 - rho0).clamp_min(0) / rho0).mean())
    assert end < 0.15 * start
    assert end == pytest.approx(mean, abs=2e-3)
    # the block expands: outward velocities at its faces
    out = ((p.x - centre) * v).sum(-1)
    assert float(out.mean()) > 0


def test_node_reports_stats_and_a_consistent_acceleration():
    """The node's acceleration is the velocity change of both solvers over dt, and its pressure
    is the constant-density solver's kappa rho (no tension)."""
    p, b = block_in_tank()
    nb = neighbours(p, b)
    rho = summation_density(p, nb, b)
    node = DfsphSolver("solver", DfsphSolver.Params(fixed_dt=2e-3))
    c = ctx()
    node.setup(c)
    g = torch.tensor([0.0, -9.81, 0.0]).expand(p.n, 3)
    out = node.run(c, p, nb, rho, [g], b)
    assert out["dt"].dt == pytest.approx(2e-3)
    assert bool((out["pressure"] >= 0).all())
    last = node.stats.last
    assert last["iterations"] >= node.params.min_iterations and last["dt"] == pytest.approx(2e-3)
    assert last["mean_density_error"] < node.params.eta
    # resting on the floor: pressure holds the column, the bottom layer is not pushed down
    bottom = p.x[:, 1] < S
    assert float(out["accel"][bottom, 1].mean()) > -0.5 * 9.81


def test_relaxation_makes_the_jacobi_iteration_converge():
    """The iteration matrix alpha A of this kernel pair has eigenvalues up to about 3.2, so the
    paper's unrelaxed step (omega = 1) diverges on the compressed block while the default 0.5
    converges to a tight tolerance in a few iterations."""
    p, b = block_in_tank(floor=False)
    centre = p.x.mean(0)
    p = replace(p, x=centre + 0.98 * (p.x - centre))
    nb = neighbours(p, b)
    rho = summation_density(p, nb, b)
    grads = PairGradients(p, nb, b)
    alpha = grads.alpha(rho)
    zero = torch.zeros_like(p.x)
    results = {om: solve_density(p, rho, grads, alpha, 2e-3, p.v, zero, eta=1e-4,
                                 min_iterations=1, max_iterations=100, omega=om)
               for om in (0.5, 1.0)}
    _, _, k, (mean, _) = results[0.5]
    assert k < 30 and mean < 1e-4
    _, _, k, (mean, _) = results[1.0]
    # it diverges: the guard (dfsph_jacobi.Best) stops it long before max_iterations, at its best
    # iterate, still far over the tolerance (without the guard it ran 100 iterations and ended
    # worse than where it started)
    assert k < 60 and 1e-3 < mean < 0.0276


def test_a_diverging_jacobi_iteration_stops_at_its_best_iterate():
    best = Best()
    errors = [(0.0030, 0.020), (0.0020, 0.030), (0.0022, 0.090), (0.0037, 0.170)]
    assert [best.read(e, k) for k, e in enumerate(errors)] == [False, False, False, True]
    assert best.err == (0.0020, 0.030) and best.state == (1,)
    assert Best().read((float("nan"), float("nan")))


def test_dfsph_survives_the_splash_preview_at_twice_its_step():
    """At 4.2 ms steps (twice the max_dt the preview had then, with keyframes at 240 a
    second) the divergence solve of the splash preview met a mode it amplifies 3.5x per
    iteration and ended in NaN at t = 0.14 s; with the guard the run goes on, the density
    error bounded: the solve holds its prediction rho + dt Drho/Dt to eta = 1 % on average,
    and the summation density of the next step differs from it by the position update's
    second-order term (measured 1.005 % at most)."""
    spec = scene(GRAPHS / "splash_preview.json", "dfsph")
    spec.run.end_time = 0.16
    spec.node("solver").params["max_dt"] = 0.0042
    errors = []

    def on_node(node_id, node, outputs, phase, inputs):
        if phase == "step" and node_id == "solver":
            errors.append(density_errors(inputs["density"], 1000.0)[0])
    res = run_graph(None, prepared=prepare(spec, [], source="test"), progress=False,
                    on_node=on_node)
    assert res.time == pytest.approx(0.16) and len(errors) == res.steps
    assert max(errors) < 0.0125 and torch.isfinite(res.state["fluid"].v).all()
