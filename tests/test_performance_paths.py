"""The optimised per-step path against the simple reference path, on the same input.

* neighbour lists with a Verlet skin: the pairs within h are exactly those of a brute-force
  search at every step, the list is rebuilt when (and only when) needed, and a run with the skin
  agrees with a run that searches every step;
* the blocked, segmented pair passes (nodes/pairs.py, density.py, forces.py) against plain
  index_add_ formulas written out here, over many steps of a small moving dam break;
* ``sum_to``'s fast path against index_add_; reordering particles changes no logged particle
  (compared by id).
"""
from __future__ import annotations

import math
from dataclasses import replace

import pytest
import torch

import sphgraph.nodes.pairs as pairs
import sphgraph.nodes.rows as rows
from sphgraph.nodes.rows import Rows
from sphgraph.nodes.density import summation_density
from sphgraph.nodes.forces import artificial_viscosity, laplacian_viscosity, pressure_acceleration
from sphgraph.nodes.kernels import spiky_gradient_normalisation
from sphgraph.nodes.eos import pressure_from_density
from sphgraph.nodes.integrators import SymplecticEuler
from sphgraph.nodes.neighbours import MIN_STEPS, NeighbourSearch, skin_to_use
from sphgraph.nodes.outputs import ParticleOutput
from sphgraph.nodes.search import radius_pairs
from sphgraph.nodes.search.order import reorder, zorder_permutation
from sphgraph.nodes.timestep import TimeStep
from sphgraph.nodes.types import Neighbours
from tests.helpers import ctx, fluid_box, tank

SPACING = 0.01
DT = 2e-4


# -- the reference path: plain formulas, (P, 3) rows, index_add_ -------------------------------

def ref_sum(index, values, n):
    out = torch.zeros((n,) + tuple(values.shape[1:]), dtype=values.dtype)
    return out.index_add_(0, index, values)


def ref_geometry(xa, a, xb, b):
    dx = xa[a] - xb[b]
    return dx, dx.norm(dim=-1)


def ref_poly6(r2, h):
    return 315.0 / (64.0 * math.pi * h ** 9) * (h * h - r2).clamp_min(0.0) ** 3


def ref_spiky(r, h):
    return -45.0 / (math.pi * h ** 6) * (h - r).clamp_min(0.0) ** 2 / r.clamp_min(1e-12 * h)


def ref_density(p, nb, b, x=None):
    x = p.x if x is None else x
    h = p.support
    _, r = ref_geometry(x, nb.i, x, nb.j)
    _, rb = ref_geometry(x, nb.bi, b.x, nb.bj)
    rho = ref_sum(nb.i, p.mass * ref_poly6(r * r, h), p.n) + p.mass * ref_poly6(torch.zeros(()), h)
    return rho + ref_sum(nb.bi, b.psi[nb.bj] * ref_poly6(rb * rb, h), p.n)


def ref_pressure(p, nb, b, rho, pr, accel=None, x=None):
    h = p.support
    x = p.x if x is None else x
    dx, r = ref_geometry(x, nb.i, x, nb.j)
    dxb, rb = ref_geometry(x, nb.bi, b.x, nb.bj)
    dpi = pr / rho ** 2
    a = ref_sum(nb.i, dx * (-p.mass * (dpi[nb.i] + dpi[nb.j]) * ref_spiky(r, h))[:, None], p.n)
    dpb = dpi[nb.bi]
    if accel is not None:           # Adami wall pressure, at the list's own geometry
        dxw, rw = ref_geometry(p.x, nb.bi, b.x, nb.bj)
        w = ref_poly6(rw * rw, h)
        head = (accel[nb.bi] * (-dxw)).sum(-1) * rho[nb.bi]
        num = ref_sum(nb.bj, (pr[nb.bi] + head) * w, b.x.shape[0])
        den = ref_sum(nb.bj, w, b.x.shape[0])
        pb = (num / den.clamp_min(1e-30)).clamp_min(0.0)
        dpb = dpb + pb[nb.bj] / p.rest_density ** 2
    cb = -b.psi[nb.bj] * dpb * ref_spiky(rb, h)
    # the pressure force's gradient is normalised on the lattice (nodes/kernels.py): a constant
    k = spiky_gradient_normalisation(p.spacing, h)
    return k * (a + ref_sum(nb.bi, dxb * cb[:, None], p.n))


def ref_artificial(p, nb, b, rho, nu, nu_b):
    h = p.support
    dx, r = ref_geometry(p.x, nb.i, p.x, nb.j)
    vdotx = ((p.v[nb.i] - p.v[nb.j]) * dx).sum(-1)
    coef = 10.0 * nu * p.mass / rho[nb.j] * vdotx / (r * r + 0.01 * h * h)
    a = ref_sum(nb.i, dx * (coef * ref_spiky(r, h))[:, None], p.n)
    dxb, rb = ref_geometry(p.x, nb.bi, b.x, nb.bj)
    vb = (p.v[nb.bi] * dxb).sum(-1)
    cb = 10.0 * nu_b / p.rest_density * b.psi[nb.bj] * vb / (rb * rb + 0.01 * h * h)
    return a + ref_sum(nb.bi, dxb * (cb * ref_spiky(rb, h))[:, None], p.n)


def ref_laplacian(p, nb, rho, mu):
    h = p.support
    _, r = ref_geometry(p.x, nb.i, p.x, nb.j)
    w = p.mass / rho[nb.j] * 45.0 / (math.pi * h ** 6) * (h - r).clamp_min(0.0)
    a = ref_sum(nb.i, w[:, None] * (p.v[nb.j] - p.v[nb.i]), p.n)
    return a * (mu / rho)[:, None]


def close(got, want, rtol=2e-5):
    """float32 agreement relative to the field's magnitude."""
    scale = float(want.abs().max()) if want.numel() else 0.0
    err = float((got - want).abs().max()) if want.numel() else 0.0
    assert err <= rtol * max(scale, 1e-30), f"max error {err:.3g} against scale {scale:.3g}"


# -- a small moving dam break -------------------------------------------------------------------

@pytest.fixture(scope="module")
def scene():
    p = fluid_box((0.0, 0.0, 0.0), (0.1, 0.1, 0.05), SPACING, velocity=(0.6, -0.2, 0.1),
                  jitter=0.1)
    b = tank(p, (0.0, 0.0, 0.0), (0.6, 0.4, 0.05))
    return p, b


class Search:
    """A neighbour node with its Verlet list carried from call to call, as the scheduler carries
    the graph state (``state.verlet``)."""

    def __init__(self, skin, backend="cell_list", adaptive=True):
        self.node = NeighbourSearch("nb", NeighbourSearch.Params(skin=skin, backend=backend,
                                                                 adaptive=adaptive))
        self.node.setup(ctx())
        self.verlet = None

    def run(self, c, p, b):
        out = self.node.run(c, p, b, self.verlet)
        self.verlet = out["verlet"]
        return out

    @property
    def builds(self):
        return self.verlet.builds

    @property
    def reuses(self):
        return self.verlet.reuses


def search(skin, backend="cell_list", adaptive=True):
    return Search(skin, backend, adaptive)


def wcsph_accel(p, nb, b):
    rho = summation_density(p, nb, b)
    pr = pressure_from_density(rho, p.rest_density, 20.0, "tait", 7.0, False)
    g = torch.tensor([0.0, -9.81, 0.0]).expand(p.n, 3)
    a_np = g + artificial_viscosity(p, nb, b, rho, 1e-4, 0.0)
    return rho, a_np + pressure_acceleration(p, nb, b, rho, pr, accel=a_np)


def advance(p, a, b):
    integ = SymplecticEuler("integrate", SymplecticEuler.Params())
    return integ.run(ctx(), p, a, TimeStep(DT, "fixed_dt"), b)["particles"]


def within(nb: Neighbours, x, xb):
    """The pairs of the list that the definition of a search at h accepts (same float test)."""
    def keep(xa, a, xs, s):
        d = xa[a] - xs[s]
        sq = d * d
        return ((sq[:, 0] + sq[:, 1]) + sq[:, 2]) < nb.radius * nb.radius
    k, kb = keep(x, nb.i, x, nb.j), keep(x, nb.bi, xb, nb.bj)
    return (nb.i[k], nb.j[k]), (nb.bi[kb], nb.bj[kb])


def test_skin_pairs_exact_every_step(scene):
    p, b = scene
    node = search(0.1, adaptive=False)      # the list itself (the adaptive choice: below)
    for _ in range(60):
        nb = node.run(ctx(), p, b)["neighbours"]
        (i, j), (bi, bj) = within(nb, p.x, b.x)
        wi, wj = radius_pairs(p.x, None, p.support, backend="brute")
        assert torch.equal(i, wi) and torch.equal(j, wj)
        wbi, wbj = radius_pairs(p.x, b.x, p.support, backend="brute")
        assert torch.equal(bi, wbi) and torch.equal(bj, wbj)
        assert nb.cutoff == pytest.approx(1.1 * p.support) and nb.radius == p.support
        p = advance(p, wcsph_accel(p, nb, b)[1], b)
    assert 2 < node.builds < node.reuses, (node.builds, node.reuses)


def test_skin_agrees_with_search_every_step(scene):
    p0, b = scene
    fast, every = search(0.1, adaptive=False), search(0.0)
    p, q = p0, p0
    for step in range(80):
        nb_f = fast.run(ctx(), p, b)["neighbours"]
        nb_e = every.run(ctx(), p, b)["neighbours"]
        rho_f, a_f = wcsph_accel(p, nb_f, b)
        rho_e, a_e = wcsph_accel(p, nb_e, b)            # same state: same results
        close(rho_f, rho_e, 1e-6)
        close(a_f, a_e, 1e-5)
        # and two independent trajectories
        p = advance(p, a_f, b)
        nb_q = every.run(ctx(), q, b)["neighbours"]
        q = advance(q, wcsph_accel(q, nb_q, b)[1], b)
    assert every.builds == 160 and 2 < fast.builds < 60
    assert float((p.x - q.x).abs().max()) < 1e-5
    assert float((p.v - q.v).abs().max()) < 1e-3


def test_skin_rebuild_triggers(scene):
    p, b = scene
    node = search(0.2)
    node.run(ctx(), p, b)
    half = 0.5 * 0.2 * p.support
    x = p.x.clone()
    x[7, 0] += 0.9 * half
    node.run(ctx(), replace(p, x=x), b)
    assert (node.builds, node.reuses) == (1, 1)
    x[7, 0] += 0.2 * half                              # now 1.1 half skins from the build
    node.run(ctx(), replace(p, x=x), b)
    assert node.builds == 2
    node.run(ctx(), replace(p, x=x, ids=p.ids.flip(0)), b)   # other particles: new list
    assert node.builds == 3
    fewer = replace(p, x=x[:-1], v=p.v[:-1], ids=p.ids[:-1])
    nb = node.run(ctx(), fewer, b)["neighbours"]
    assert node.builds == 4 and int(nb.i.max()) < fewer.n
    node.run(ctx(), fewer, None)                       # the boundary changed
    assert node.builds == 5


def test_adaptive_skin_follows_the_motion_per_step(scene):
    """The list is searched with the skin only while MIN_STEPS steps of the motion fit in half
    the skin: a flow that outruns the skin gets searches within h alone, a slow one the skin
    again, and every step's pairs within h are a brute-force search's (the particles move
    relative to each other, in random directions); ``adaptive: false`` keeps the skin."""
    p, b = scene
    h, skin = p.support, 0.1 * p.support
    gen = torch.Generator().manual_seed(5)

    def shifted(q, d):                     # every particle moved by d, each its own way
        u = torch.randn(q.n, 3, generator=gen, dtype=q.x.dtype)
        return replace(q, x=q.x + d * u / u.norm(dim=-1, keepdim=True))

    def cutoffs(node, q, steps, d):
        out = []
        for _ in range(steps):
            q = shifted(q, d)
            nb = node.run(ctx(), q, b)["neighbours"]
            (i, j), (bi, bj) = within(nb, q.x, b.x)
            wi, wj = radius_pairs(q.x, None, h, backend="brute")
            wbi, wbj = radius_pairs(q.x, b.x, h, backend="brute")
            assert torch.equal(i, wi) and torch.equal(j, wj)
            assert torch.equal(bi, wbi) and torch.equal(bj, wbj)
            out.append(nb.cutoff / h)
        return q, out

    node = search(0.1)
    assert node.run(ctx(), p, b)["neighbours"].cutoff == pytest.approx(1.1 * h)  # from rest
    # a whole skin a step: the list with the skin is gone after its first step, then every
    # search is at h alone
    q, seen = cutoffs(node, p, 4, skin)
    assert seen == [pytest.approx(1.0)] * 4 and node.builds == 5 and node.reuses == 0
    # slow again (a tenth of the rebuild distance a step, under 1 / MIN_STEPS of it): the
    # next search, told by the last step's motion, has the skin, and its list lasts
    slow = 0.1 * 0.5 * skin
    assert MIN_STEPS * slow < 0.5 * skin
    q, seen = cutoffs(node, q, 5, slow)
    assert seen == [pytest.approx(1.1)] * 5 and node.builds == 6 and node.reuses == 4
    # fast again: the long-lived list's mean motion lags, so at most two more steps have the
    # skin, then searches within h alone
    q, seen = cutoffs(node, q, 5, 0.4 * skin)
    assert seen[2:] == [pytest.approx(1.0)] * 3
    fixed = search(0.1, adaptive=False)
    fixed.run(ctx(), p, b)
    _, seen = cutoffs(fixed, p, 4, skin)
    assert seen == [pytest.approx(1.1)] * 4 and fixed.builds == 5
    # the choice itself: the skin when MIN_STEPS steps of the motion stay within half of it
    assert skin_to_use(skin, 0.5 * skin / MIN_STEPS) == skin
    assert skin_to_use(skin, 0.5 * skin / MIN_STEPS * 1.01) == 0.0


@pytest.mark.parametrize("backend", ["brute", "cell_list"])
def test_skin_zero_is_a_plain_search(scene, backend):
    p, b = scene
    nb = search(0.0, backend).run(ctx(), p, b)["neighbours"]
    wi, wj = radius_pairs(p.x, None, p.support, backend="brute")
    assert torch.equal(nb.i, wi) and torch.equal(nb.j, wj) and nb.cutoff == nb.radius


def test_passes_match_reference_over_many_steps(scene):
    p, b = scene
    node = search(0.1)
    for step in range(20):
        nb = node.run(ctx(), p, b)["neighbours"]
        dx, r = ref_geometry(p.x, nb.i, p.x, nb.j)
        close(nb.dx, dx, 1e-6)
        close(nb.r, r, 1e-6)
        rho = summation_density(p, nb, b)
        close(rho, ref_density(p, nb, b), 1e-6)
        pr = pressure_from_density(rho, p.rest_density, 20.0, "tait", 7.0, False) + 10.0
        a_np = torch.tensor([0.0, -9.81, 0.0]).expand(p.n, 3)
        close(pressure_acceleration(p, nb, b, rho, pr), ref_pressure(p, nb, b, rho, pr))
        close(pressure_acceleration(p, nb, b, rho, pr, accel=a_np),
              ref_pressure(p, nb, b, rho, pr, accel=a_np))
        x_star = p.x + DT * p.v                           # PCISPH's predicted positions
        close(summation_density(p, nb, b, x=x_star), ref_density(p, nb, b, x=x_star), 1e-6)
        close(pressure_acceleration(p, nb, b, rho, pr, x=x_star, accel=a_np),
              ref_pressure(p, nb, b, rho, pr, accel=a_np, x=x_star))
        close(artificial_viscosity(p, nb, b, rho, 1e-4, 2e-4),
              ref_artificial(p, nb, b, rho, 1e-4, 2e-4))
        close(laplacian_viscosity(p, nb, rho, 0.05), ref_laplacian(p, nb, rho, 0.05))
        p = advance(p, wcsph_accel(p, nb, b)[1], b)


def test_blocks_cover_every_row(scene, monkeypatch):
    p, b = scene
    monkeypatch.setattr(rows, "BLOCK_PAIRS", 97)        # many small blocks
    nb = search(0.1).run(ctx(), p, b)["neighbours"]
    close(summation_density(p, nb, b), ref_density(p, nb, b), 1e-6)
    blocks = nb.rows.blocks
    assert blocks[0][0] == 0 and blocks[-1][1] == p.n and blocks[-1][3] == nb.i.numel()
    assert all(a[1] == c[0] and a[3] == c[2] for a, c in zip(blocks, blocks[1:]))


def test_sum_to_fast_path():
    g = torch.Generator().manual_seed(3)
    n = 50
    index = torch.sort(torch.randint(0, n - 5, (400,), generator=g)).values + 2   # empty rows
    v1 = torch.rand(400, generator=g)
    v3 = torch.rand(3, 400, generator=g).t()                                    # axis-by-axis
    want1, want3 = ref_sum(index, v1, n), ref_sum(index, v3.contiguous(), n)
    plain = index.clone()
    assert torch.equal(pairs.sum_to(plain, v1, n), want1)                       # plain index
    sorted_index = Rows(index, n)
    close(pairs.sum_to(sorted_index, v1, n), want1, 1e-6)
    close(pairs.sum_to(sorted_index, v3, n), want3, 1e-6)
    close(pairs.sum_to(sorted_index, v3.contiguous(), n), want3, 1e-6)
    assert pairs.sum_to(sorted_index, v1, n + 3).shape == (n + 3,)              # other n: generic


def test_compile_option_falls_back(scene, monkeypatch):
    """With SPHGRAPH_COMPILE set and torch.compile unusable, the passes warn and run eagerly."""
    p, b = scene
    monkeypatch.setenv("SPHGRAPH_COMPILE", "1")
    monkeypatch.setattr(pairs, "_COMPILED", {})
    monkeypatch.setattr(pairs, "_COMPILE_FAILED", set())

    def broken(fn, **kw):
        def run(*a):
            raise RuntimeError("no C++ compiler")
        return run
    monkeypatch.setattr(torch, "compile", broken)
    nb = search(0.1).run(ctx(), p, b)["neighbours"]
    with pytest.warns(UserWarning, match="torch.compile"):
        rho = summation_density(p, nb, b)
    close(rho, ref_density(p, nb, b), 1e-6)


class _Capture:
    def __init__(self):
        self.messages = []

    def channel(self, topic, schema_name, schema):
        outer = self

        class C:
            def write(self, t, msg):
                outer.messages.append(msg)
        return C()


def test_reordering_changes_no_logged_particle(scene, monkeypatch):
    p0, b = scene
    seen = []
    import sphgraph.nodes.outputs as outputs
    monkeypatch.setattr(outputs, "pointcloud_message",
                        lambda t, fields: seen.append({k: v.clone() for k, v in fields.items()}))

    def run(reorder_at):
        out = ParticleOutput("particles", ParticleOutput.Params(fps=1000.0))
        c = ctx()
        c.output = _Capture()
        out.setup(c)
        node, p = search(0.1), p0
        for step in range(40):
            if step == reorder_at:
                p = reorder(p, zorder_permutation(p.x, p.support))
            nb = node.run(c, p, b)["neighbours"]
            out.run(c, p)
            p = advance(p, wcsph_accel(p, nb, b)[1], b)
        frames = list(seen)
        seen.clear()
        return frames

    plain, shuffled = run(None), run(10)
    assert len(plain) == len(shuffled) > 5
    perm = zorder_permutation(p0.x, p0.support)
    assert not torch.equal(perm, torch.arange(p0.n))     # the reordering does move particles
    for f, g in zip(plain, shuffled):
        assert torch.equal(f["id"], g["id"])              # written in id order
        for k in ("x", "y", "z", "vx", "vy", "vz"):
            assert float((f[k] - g[k]).abs().max()) <= 1e-4, k


def test_zorder_permutation_is_a_permutation(scene):
    p, _ = scene
    perm = zorder_permutation(p.x, p.support)
    assert torch.equal(torch.sort(perm).values, torch.arange(p.n))
    q = reorder(p, perm)
    assert torch.equal(q.x, p.x[perm]) and torch.equal(q.ids, p.ids[perm])
    assert zorder_permutation(p.x[:0], 1.0).numel() == 0
