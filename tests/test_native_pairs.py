"""The native pair kernels (nodes/native_pairs.py, .cpp) against the torch bodies they replace.

* every registered body on random pair sets (empty rows, walls), float32 and float64: the same
  sums bit for bit, with the receiving index passed as the sorted index itself or as a copy;
  Adami's wall pressure also over its unsorted wall-sample index;
* pair_geometry: dx bit for bit; r bit for bit the correctly rounded sqrt((dx^2 + dy^2) + dz^2)
  of the search, within 2 ulp of torch's (its addcmul fuses multiply-adds, its AVX-512 sqrt is
  not correctly rounded);
* a small dam break, 300 steps, SPHGRAPH_NATIVE=1 against 0: the same particles to float32
  tolerance; DFSPH's alpha and both of its solves on it: bit for bit; DFSPH's fused iteration
  (residual, update) against the tensor operations it replaces, with and without walls,
  float32 and float64: bit for bit;
* SPHGRAPH_NATIVE=0 never calls the native code; a failed build warns once, in one line, and
  the torch path runs.
"""
from __future__ import annotations

import math
import warnings
from dataclasses import replace

import numpy as np
import pytest
import torch

import sphgraph.nodes.native_pairs as native
import sphgraph.nodes.pairs as pairs
from sphgraph.nodes.native_build import Extension
from sphgraph.nodes.rows import Rows
from sphgraph.nodes import density, dfsph, forces
from sphgraph.nodes import dfsph_jacobi as jacobi
from sphgraph.nodes.search import radius_pairs
from tests.helpers import ctx
from tests.test_performance_paths import advance, scene, search, wcsph_accel  # noqa: F401

DTYPES = [torch.float32, torch.float64]


@pytest.fixture(scope="module")
def ext():
    module = native.extension()
    assert module is not None, f"the native pair kernels do not build: {native.EXTENSION.error}"
    return module


def torch_path(monkeypatch, fn, *args):
    with monkeypatch.context() as m:
        m.setenv("SPHGRAPH_NATIVE", "0")
        return fn(*args)


def native_path(monkeypatch, fn, *args):
    """fn(*args) with the native path on, checking that it ran natively."""
    calls = []
    real = native.row_sums

    def spy(*a):
        out = real(*a)
        calls.append(out is not None)
        return out
    with monkeypatch.context() as m:
        m.setenv("SPHGRAPH_NATIVE", "1")
        m.setattr(native, "row_sums", spy)
        out = fn(*args)
    assert calls and all(calls), "the native path did not run"
    return out


def random_pairs(dtype, seed=0, n=700, m=300, h=0.05):
    """Particles in a box with a cluster of wall samples; pairs within 1.1 h (a Verlet list:
    some pairs beyond h), sorted by fluid particle; a few particles with no neighbours."""
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(n, 3, generator=g, dtype=dtype) * 0.25
    x[:5] += 10.0                                         # isolated: empty rows
    xb = torch.rand(m, 3, generator=g, dtype=dtype) * torch.tensor([0.25, 0.02, 0.25], dtype=dtype)
    i, j = radius_pairs(x, None, 1.1 * h)
    bi, bj = radius_pairs(x, xb, 1.1 * h)
    with torch.no_grad():
        dx, r = torch_geometry(x, i, x, j)
        bdx, br = torch_geometry(x, bi, xb, bj)

    def f(*shape, lo=0.0, scale=1.0):
        return lo + scale * torch.rand(*shape, generator=g, dtype=dtype)
    return dict(n=n, m=m, h=h, i=i, j=j, bi=bi, bj=bj, rows=Rows(i, n), wall_rows=Rows(bi, n),
                dxt=dx.t(), r=r, bdxt=bdx.t(), br=br,
                vt=f(3, n, lo=-1.0, scale=2.0), rho=f(n, lo=990.0, scale=20.0),
                dpi=f(n, scale=1e-3), psi=f(m, scale=0.1), pb=f(m, scale=100.0),
                at=f(3, n, lo=-10.0, scale=20.0), pressure=f(n, scale=100.0),
                cp=f(r.numel(), lo=-3.0, scale=2.0), cb=f(br.numel(), lo=-3.0, scale=2.0),
                cs=f(r.numel(), lo=-5.0, scale=3.0), cbs=f(br.numel(), lo=-5.0, scale=3.0))


def torch_geometry(xa, a, xb, b):
    import os
    old = os.environ.get("SPHGRAPH_NATIVE")
    os.environ["SPHGRAPH_NATIVE"] = "0"
    try:
        return pairs.pair_geometry(xa, a, xb, b)
    finally:
        if old is None:
            del os.environ["SPHGRAPH_NATIVE"]
        else:
            os.environ["SPHGRAPH_NATIVE"] = old


def scaled(pair_args, h):
    """(dxt, r, i, j) with r replaced by each pair's spiky scale, computed by the torch body's
    own rule."""
    dxt, r, *rest = pair_args
    return (dxt, forces._spiky(r, h), *rest)


def passes(d, self_index=True):
    """(name, index, n, body, pair_args, other_args, width) of every registered body."""
    h, c9 = d["h"], 315.0 / (64.0 * math.pi * d["h"] ** 9)
    i, bi = (d["i"], d["bi"]) if self_index else (d["i"].clone(), d["bi"].clone())
    fl, wl = (d["dxt"], d["r"], i, d["j"]), (d["bdxt"], d["br"], bi, d["bj"])
    return [
        ("poly6", d["rows"], d["n"], density.POLY6, (d["r"],), (h, 0.02 * c9), None),
        ("wall_poly6", d["wall_rows"], d["n"], density.WALL_POLY6, (d["br"], d["bj"]),
         (d["psi"], h, c9), None),
        ("pressure", d["rows"], d["n"], forces.PRESSURE, fl, (d["dpi"], h, -0.02), 3),
        ("pressure_wall", d["wall_rows"], d["n"], forces.PRESSURE_WALL, wl,
         (d["dpi"], d["psi"], h), 3),
        ("pressure_wall_adami", d["wall_rows"], d["n"], forces.PRESSURE_WALL_ADAMI, wl,
         (d["dpi"], d["psi"], d["pb"], h, 1e-6), 3),
        # the same three with each pair's spiky scale precomputed (forces.pressure_scales)
        ("pressure (scaled)", d["rows"], d["n"], forces.PRESSURE, scaled(fl, h),
         (d["dpi"], None, -0.02), 3),
        ("pressure_wall (scaled)", d["wall_rows"], d["n"], forces.PRESSURE_WALL, scaled(wl, h),
         (d["dpi"], d["psi"], None), 3),
        ("pressure_wall_adami (scaled)", d["wall_rows"], d["n"], forces.PRESSURE_WALL_ADAMI,
         scaled(wl, h), (d["dpi"], d["psi"], d["pb"], None, 1e-6), 3),
        ("artificial", d["rows"], d["n"], forces.ARTIFICIAL, fl,
         (d["vt"], d["rho"], h, 2e-5), 3),
        ("artificial_wall", d["wall_rows"], d["n"], forces.ARTIFICIAL_WALL, wl,
         (d["vt"], d["psi"], h, 2e-7), 3),
        ("laplacian", d["rows"], d["n"], forces.LAPLACIAN, (d["r"], i, d["j"]),
         (d["vt"], d["rho"], h, 0.7), 3),
        ("continuity", d["rows"], d["n"], dfsph.CONTINUITY, (d["dxt"], d["cp"], i, d["j"]),
         (d["vt"],), None),
        ("continuity_wall", d["wall_rows"], d["n"], dfsph.CONTINUITY_WALL,
         (d["bdxt"], d["cb"], bi), (d["vt"],), None),
        ("alpha_sums", d["rows"], d["n"], dfsph.ALPHA_SUMS, (d["dxt"], d["cp"], d["cs"], d["r"]),
         (), 7),
        ("alpha_sums (walls)", d["wall_rows"], d["n"], dfsph.ALPHA_SUMS,
         (d["bdxt"], d["cb"], d["cbs"], d["br"]), (), 7),
    ]


def test_every_pair_term_names_a_native_kernel():
    bodies = [v for mod in (density, forces, dfsph) for v in vars(mod).values()
              if isinstance(v, pairs.PairBody)]
    # + the wall pressure; alpha_sums is tested on fluid and wall pairs
    # - 3: the pressure terms are tested with and without their scales precomputed
    assert len(bodies) == len(passes(random_pairs(torch.float32))) + 1 - 1 - 3
    assert sorted(b.native for b in bodies) == sorted(native.KERNELS)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("self_index", [True, False])
def test_bodies_match_torch(ext, monkeypatch, dtype, self_index):
    d = random_pairs(dtype, seed=1 + self_index)
    assert d["i"].numel() > 5000 and d["bi"].numel() > 500
    for name, index, n, body, pa, oa, width in passes(d, self_index):
        want = torch_path(monkeypatch, pairs.blocked_sum, index, n, body, pa, oa, width)
        got = native_path(monkeypatch, pairs.blocked_sum, index, n, body, pa, oa, width)
        assert got.shape == want.shape and got.dtype == dtype, name
        assert want.abs().max() > 0, name
        assert torch.equal(got, want), f"{name}: max error {(got - want).abs().max():.3g}"


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("path", ["torch", "native"])
def test_precomputed_pressure_scales_change_no_bit(ext, monkeypatch, dtype, path):
    """The pressure terms summed with the step's spiky scales read from pressure_scales'
    arrays are the sums that compute them per pair, bit for bit, on either path."""
    d = random_pairs(dtype, seed=7)
    run = torch_path if path == "torch" else native_path
    by_name = {name: case for name, *case in passes(d)}
    for name in ("pressure", "pressure_wall", "pressure_wall_adami"):
        computed = run(monkeypatch, pairs.blocked_sum, *by_name[name])
        read = run(monkeypatch, pairs.blocked_sum, *by_name[name + " (scaled)"])
        assert computed.abs().max() > 0, name
        assert torch.equal(read, computed), name


@pytest.mark.parametrize("dtype", DTYPES)
def test_wall_pressure_sorted_and_unsorted(ext, monkeypatch, dtype):
    d = random_pairs(dtype, seed=5)
    args = ((d["bdxt"], d["br"], d["bi"]),
            (d["pressure"], d["rho"], d["at"], d["h"], 315.0 / (64.0 * math.pi * d["h"] ** 9)))
    body = forces.WALL_PRESSURE
    want = torch_path(monkeypatch, pairs.blocked_sum, d["bj"], d["m"], body, *args, 2)
    got = native_path(monkeypatch, pairs.blocked_sum, d["bj"], d["m"], body, *args, 2)
    assert torch.equal(got, want)                          # bj not sorted: pair-order scatter
    order = torch.sort(d["bj"], stable=True).indices       # sorted by wall sample: row sums
    bj = Rows(d["bj"][order], d["m"])
    sargs = ((d["bdxt"][:, order], d["br"][order], d["bi"][order]), args[1])
    want = torch_path(monkeypatch, pairs.blocked_sum, bj, d["m"], body, *sargs, 2)
    got = native_path(monkeypatch, pairs.blocked_sum, bj, d["m"], body, *sargs, 2)
    assert torch.equal(got, want)


@pytest.mark.parametrize("dtype", DTYPES)
def test_pair_geometry(ext, monkeypatch, dtype):
    d = random_pairs(dtype, seed=7)
    x = torch.rand(d["n"], 3, dtype=dtype)
    want_dx, want_r = torch_path(monkeypatch, pairs.pair_geometry, x, d["i"], x, d["j"])
    monkeypatch.setenv("SPHGRAPH_NATIVE", "1")
    dx, r = pairs.pair_geometry(x, d["i"], x, d["j"])
    assert dx.t().is_contiguous() and dx.shape == want_dx.shape
    assert torch.equal(dx, want_dx)
    eps = torch.finfo(dtype).eps
    assert float(((r - want_r).abs() / want_r.clamp_min(1e-30)).max()) <= 2 * eps
    sq = dx * dx                                 # the search's own sum order, and a correctly
    plain = ((sq[:, 0] + sq[:, 1]) + sq[:, 2]).numpy()      # rounded sqrt (torch's AVX-512
    assert torch.equal(r, torch.from_numpy(np.sqrt(plain)))  # sqrt is within an ulp)
    with pytest.raises(RuntimeError, match="out of range"):
        pairs.pair_geometry(x, d["i"], x, d["j"] + d["n"])


def test_bad_index_raises(ext, monkeypatch):
    d = random_pairs(torch.float32, seed=9)
    monkeypatch.setenv("SPHGRAPH_NATIVE", "1")
    j = d["j"].clone()
    j[3] = d["n"] + 4
    with pytest.raises(RuntimeError, match="out of range"):
        pairs.blocked_sum(d["rows"], d["n"], forces.PRESSURE, (d["dxt"], d["r"], d["i"], j),
                          (d["dpi"], d["h"], -1.0), 3)


def test_an_index_checked_once_is_checked_again_after_a_write(ext, monkeypatch):
    """The kernels remember the indices they have checked (a neighbour list's, read by every
    pass): a write in place into one, or a smaller bound, is still caught."""
    d = random_pairs(torch.float32, seed=9)
    monkeypatch.setenv("SPHGRAPH_NATIVE", "1")
    j = d["j"].clone()
    args = (d["rows"], d["n"], forces.PRESSURE, (d["dxt"], d["r"], d["i"], j))
    good = pairs.blocked_sum(*args, (d["dpi"], d["h"], -1.0), 3)
    assert torch.equal(pairs.blocked_sum(*args, (d["dpi"], d["h"], -1.0), 3), good)
    with pytest.raises(RuntimeError, match="out of range"):     # the same j, fewer particles
        pairs.blocked_sum(*args, (d["dpi"][: int(j.max())], d["h"], -1.0), 3)
    j[3] = d["n"] + 4                                 # in place: its version counter moves
    with pytest.raises(RuntimeError, match="out of range"):
        pairs.blocked_sum(*args, (d["dpi"], d["h"], -1.0), 3)
    j[3] = -1
    with pytest.raises(RuntimeError, match="out of range"):
        pairs.blocked_sum(*args, (d["dpi"], d["h"], -1.0), 3)
    j[3] = d["j"][3]                                  # good again
    assert torch.equal(pairs.blocked_sum(*args, (d["dpi"], d["h"], -1.0), 3), good)
    view = j[5:]                                      # a write through a view of j
    view[0] = d["n"]
    with pytest.raises(RuntimeError, match="out of range"):
        pairs.blocked_sum(*args, (d["dpi"], d["h"], -1.0), 3)
    view[0] = d["j"][5]
    assert torch.equal(pairs.blocked_sum(*args, (d["dpi"], d["h"], -1.0), 3), good)
    j.data[7] = d["n"]                 # .data: the same memory, a version counter of its own
    with pytest.raises(RuntimeError, match="out of range"):   # its own entry, checked afresh
        pairs.blocked_sum(d["rows"], d["n"], forces.PRESSURE, (d["dxt"], d["r"], d["i"], j.data),
                          (d["dpi"], d["h"], -1.0), 3)


def test_other_dtypes_and_mixed_run_torch(ext, monkeypatch):
    d = random_pairs(torch.float32, seed=11)
    monkeypatch.setenv("SPHGRAPH_NATIVE", "1")
    psi64 = d["psi"].double()                       # mixed dtypes: the torch path
    args = (d["wall_rows"], d["n"], density.WALL_POLY6, (d["br"], d["bj"]), (psi64, d["h"], 1.0),
            None)
    assert torch.equal(pairs.blocked_sum(*args), torch_path(monkeypatch, pairs.blocked_sum, *args))
    assert native.row_sums(d["bi"], d["n"], d["wall_rows"].offsets,
                           "wall_poly6", (d["br"], d["bj"]),
                           (psi64, d["h"], 1.0)) is None


def run_dam_break(p, b, steps):
    node = search(0.1)
    for _ in range(steps):
        nb = node.run(ctx(), p, b)["neighbours"]
        p = advance(p, wcsph_accel(p, nb, b)[1], b)
    return p


def test_dam_break_native_matches_torch(ext, scene, monkeypatch):  # noqa: F811
    p, b = scene
    monkeypatch.setenv("SPHGRAPH_NATIVE", "0")
    want = run_dam_break(p, b, 300)
    monkeypatch.setenv("SPHGRAPH_NATIVE", "1")
    calls = []
    real = native.row_sums
    monkeypatch.setattr(native, "row_sums", lambda *a: calls.append(1) or real(*a))
    got = run_dam_break(p, b, 300)
    assert len(calls) >= 300 * 5
    moved = float((want.x - p.x).abs().max())
    assert moved > p.spacing                               # the flow went somewhere
    assert float((got.x - want.x).abs().max()) < 1e-5
    # velocities agree to float32 tolerance, but for the odd particle whose last step clamped
    # it at a wall in one run and not in the other (it loses its velocity into the wall): on
    # an AVX2 CPU one of the 500 particles does by step 300, 0.44 m/s apart
    dv = (got.v - want.v).abs().amax(1)
    tol = 1e-3 * max(float(want.v.abs().max()), 1.0)
    assert int((dv > tol).sum()) <= max(1, p.n // 100)
    assert float(dv.median()) < 0.1 * tol


def dfsph_solves(p, b, nb):
    """alpha, both DFSPH solves on the jittered dam break (Bender & Koschier 2017, Algs. 2-3)."""
    rho = density.summation_density(p, nb, b)
    grads = dfsph.PairGradients(p, nb, b)
    alpha = grads.alpha(rho)
    g = torch.tensor([0.0, -9.81, 0.0], dtype=p.x.dtype).expand(p.n, 3)
    v, kv, _, _ = jacobi.solve_divergence(p, rho, grads, alpha, 2e-3, 1e-4, 20, 0.5)
    v, kappa, k, err = jacobi.solve_density(p, rho, grads, alpha, 2e-3, v + 2e-3 * g, g,
                                            1e-4, 2, 20, 0.5)
    return grads.density_rate(p.v), v, kappa, (kv, k, err)


def spy_fused(monkeypatch):
    """The names of the fused DFSPH kernels called from now on (nodes.dfsph.fused_kernels)."""
    calls = []
    real = dfsph.fused_kernels

    class Spy:
        def __init__(self, ext):
            self.ext = ext

        def __getattr__(self, name):
            calls.append(name)
            return getattr(self.ext, name)
    monkeypatch.setattr(dfsph, "fused_kernels", lambda p: None if real(p) is None
                        else Spy(real(p)))
    return calls


def as_dtype(p, nb, b, dtype):
    """The particles, their neighbours and walls with every float tensor in ``dtype``."""
    p = replace(p, x=p.x.to(dtype), v=p.v.to(dtype))
    dxt, bdxt = nb.dx.t().to(dtype).contiguous(), nb.bdx.t().to(dtype).contiguous()
    nb = replace(nb, dx=dxt.t(), r=nb.r.to(dtype), bdx=bdxt.t(), br=nb.br.to(dtype))
    if b is not None:
        b = replace(b, x=b.x.to(dtype), psi=b.psi.to(dtype))
    return p, nb, b


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("walls", [True, False])
def test_fused_dfsph_iteration_is_its_composition_bit_for_bit(ext, scene, monkeypatch, dtype,  # noqa: F811
                                                              walls):
    """PairGradients.alpha, .residual and .update (one native call each) against the tensor
    operations they fuse, on the jittered dam break with and without its tank's walls, both
    residuals (density and divergence) and both wall-pressure heads (gravity, none)."""
    p, b = scene
    nb = search(0.1).run(ctx(), p, b if walls else None)["neighbours"]
    p, nb, b = as_dtype(p, nb, b if walls else None, dtype)
    g = torch.Generator().manual_seed(3)
    rho = density.summation_density(p, nb, b)
    v = p.v + 0.3 * torch.randn(p.n, 3, generator=g, dtype=dtype)
    kappa = torch.rand(p.n, generator=g, dtype=dtype) * 50.0
    grads = dfsph.PairGradients(p, nb, b)
    assert grads.fused is not None and grads.walls == walls
    gain = 0.5 * grads.alpha(rho) / (2e-3 * 2e-3)
    gravity = torch.tensor([0.0, -9.81, 0.0], dtype=dtype).expand(p.n, 3).contiguous()
    out = {}
    for fused in (True, False):
        if not fused:
            grads.fused = None
        out[fused, "alpha"] = (grads.alpha(rho),)
        for density_mode in (True, False):
            r = grads.residual(v, rho, 2e-3, density_mode)
            for name, accel in (("gravity", gravity), ("none", torch.zeros_like(gravity))):
                vn, kn = grads.update(kappa, gain, r, rho, accel, v, 2e-3)
                out[fused, density_mode, name] = (r, vn, kn)
    for key in [k for k in out if k[0]]:
        got, want = out[key], out[(False,) + key[1:]]
        assert all(torch.equal(a, w) for a, w in zip(got, want)), key
    alpha = out[True, "alpha"][0]
    assert bool((alpha > 0).all()) and float(alpha.max()) > 1.5 * float(alpha.min())
    r, vn, kn = out[True, True, "gravity"]
    assert float((vn - v).abs().max()) > 0 and bool((kn > 0).any()) and bool((kn == 0).any())


def test_dfsph_native_matches_torch_on_the_dam_break(ext, scene, monkeypatch):  # noqa: F811
    p, b = scene
    monkeypatch.setenv("SPHGRAPH_NATIVE", "0")
    nb = search(0.1).run(ctx(), p, b)["neighbours"]    # one list (native r is within 2 ulp)
    want = dfsph_solves(p, b, nb)
    monkeypatch.setenv("SPHGRAPH_NATIVE", "1")
    kernels = []
    real = native.row_sums
    monkeypatch.setattr(native, "row_sums", lambda *a: kernels.append(a[3]) or real(*a))
    fused = spy_fused(monkeypatch)
    got = dfsph_solves(p, b, nb)
    assert {"continuity", "continuity_wall"} <= set(kernels)
    assert {"dfsph_alpha", "dfsph_solve"} <= set(fused)     # alpha, each solve in one call
    assert want[0].abs().max() > 0 and want[3][0] + want[3][1] > 2   # it iterated
    for w, g in zip(want[:3], got[:3]):
        assert torch.equal(g, w)                   # the same arithmetic: bit for bit
    assert got[3] == want[3]                       # same iterations, same errors


SOLVES = {   # (omega, eta, min_iterations, max_iterations, guard): how each solve stops
    "tolerance": (0.5, 1e-4, 2, 40, True),
    "min_iterations": (0.5, 0.5, 3, 40, True),  # eta met at once: the density solve reads from 3
    "max_iterations": (0.5, 1e-9, 2, 3, True),
    "first_read": (0.5, 1e-4, 5, 2, True),     # min_iterations over max: read at max alone
    "diverging": (1.9, 1e-9, 1, 60, True),      # omega alpha A far over 2: the guard stops it
    "unguarded": (1.9, 1e-9, 1, 8, False),      # the same, run on to max_iterations
}


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("walls", [True, False])
@pytest.mark.parametrize("case", list(SOLVES))
def test_whole_dfsph_solve_is_its_loop_bit_for_bit(ext, scene, monkeypatch, dtype, walls,  # noqa: F811
                                                   case):
    """PairGradients.solve (both solves, each one native call) against the Python loops of
    nodes/dfsph_jacobi.py over the same fused iterations, on the jittered dam break with and
    without walls, for every way a solve stops: the tolerance (the divergence solve at once,
    the density solve after its first reads at min_iterations), max_iterations, min_iterations
    over max_iterations, the divergence guard (at the best iterate) and the guard off."""
    omega, eta, min_it, max_it, guard = SOLVES[case]
    factor = jacobi.DIVERGING
    if not guard:
        monkeypatch.setattr(jacobi, "DIVERGING", None)
    p, b = scene
    nb = search(0.1).run(ctx(), p, b if walls else None)["neighbours"]
    p, nb, b = as_dtype(p, nb, b if walls else None, dtype)
    gen = torch.Generator().manual_seed(5)       # a divergent start for the divergence solve
    p = replace(p, v=p.v + 0.3 * torch.randn(p.n, 3, generator=gen, dtype=dtype))
    rho = density.summation_density(p, nb, b)
    dt = 2e-3
    g = torch.tensor([0.0, -9.81, 0.0], dtype=dtype).expand(p.n, 3).contiguous()
    out = {}
    for whole in (True, False):
        calls = spy_fused(monkeypatch)
        grads = dfsph.PairGradients(p, nb, b)
        grads.whole = whole
        alpha = grads.alpha(rho)
        div = jacobi.solve_divergence(p, rho, grads, alpha, dt, eta, max_it, omega)
        dens = jacobi.solve_density(p, rho, grads, alpha, dt, div[0] + dt * g, g, eta, min_it,
                                    max_it, omega)
        out[whole] = (div, dens)
        assert ("dfsph_solve" in calls) == whole and ("dfsph_update" in calls) != whole
    (dv, dd), (wv, wd) = out[True], out[False]
    assert torch.equal(dv[0], wv[0]) and dv[1:] == wv[1:]           # v, k, errors before/after
    assert torch.equal(dd[0], wd[0]) and torch.equal(dd[1], wd[1]) and dd[2:] == wd[2:]
    # each case stops both solves as its name says (the divergence solve reads from k = 0)
    kv, first, (mean_v, max_v) = dv[1], dv[2], dv[3]
    k, (mean, mx) = dd[2], dd[3]
    if case == "tolerance":
        assert 2 <= k < max_it and mean < eta and kv < max_it and mean_v < eta
    elif case == "min_iterations":
        assert kv == 0 and k == min_it and mean < eta
    elif case in ("max_iterations", "first_read"):
        assert k == kv == max_it and mean > eta and mean_v > eta
    elif case == "unguarded":     # the guard would have stopped it: the max grew over 8x
        assert k == kv == max_it and not max_v <= factor * first[1]
    else:                  # stopped by the guard, well before max_iterations, at its best
        assert k < max_it and kv < max_it and mean > eta and math.isfinite(mx)
        assert mean_v <= first[0] and bool(torch.isfinite(dd[0]).all())


def test_native_off_never_calls_native(scene, monkeypatch):  # noqa: F811
    p, b = scene
    monkeypatch.setenv("SPHGRAPH_NATIVE", "0")

    def boom(*a):
        raise AssertionError("native path used with SPHGRAPH_NATIVE=0")
    monkeypatch.setattr(native, "row_sums", boom)
    monkeypatch.setattr(native, "geometry", boom)
    run_dam_break(p, b, 3)


def test_build_failure_warns_once_and_falls_back(scene, monkeypatch):  # noqa: F811
    p, b = scene
    monkeypatch.setenv("SPHGRAPH_NATIVE", "0")
    nb = search(0.1).run(ctx(), p, b)["neighbours"]
    want = wcsph_accel(p, nb, b)

    def broken():
        raise RuntimeError("Error building extension 'sphgraph_native_pairs': [1/2] c++ ...\n"
                           "native_pairs.cpp:1: fatal error: torch/extension.h: No such file\n"
                           "ninja: build stopped")
    e = native.EXTENSION
    monkeypatch.setattr(native, "EXTENSION", Extension(e.name, e.source, e.what, build=broken))
    monkeypatch.setenv("SPHGRAPH_NATIVE", "1")
    with pytest.warns(RuntimeWarning, match="native pair kernels unavailable") as record:
        got = wcsph_accel(p, nb, b)
    assert len(record) == 1 and "\n" not in str(record[0].message)
    assert "fatal error" in str(record[0].message)
    assert all(torch.equal(g, w) for g, w in zip(got, want))
    with warnings.catch_warnings():
        warnings.simplefilter("error")                     # once: no second warning
        wcsph_accel(p, nb, b)
        pairs.pair_geometry(p.x, nb.i, p.x, nb.j)


def test_self_index_rows_beyond_the_array_raise(ext, monkeypatch):
    """A receiving index passed as the sorted index itself (the kernel uses the row) is bounds-
    checked too: per-particle arrays shorter than the rows raise as the torch path does, instead
    of reading past their end."""
    d = random_pairs(torch.float32, seed=13)
    k = int(d["bi"].max()) // 2                                  # rows >= k have wall pairs
    wl = (d["bdxt"], d["br"], d["bi"], d["bj"])
    cases = [(forces.PRESSURE_WALL, (d["dpi"][:k].clone(), d["psi"], d["h"])),
             (forces.ARTIFICIAL_WALL, (d["vt"][:, :k].contiguous(), d["psi"], d["h"], 1.0))]
    for body, oa in cases:
        with pytest.raises(IndexError):
            torch_path(monkeypatch, pairs.blocked_sum, d["wall_rows"], d["n"], body, wl, oa, 3)
        monkeypatch.setenv("SPHGRAPH_NATIVE", "1")
        with pytest.raises(RuntimeError, match="out of range"):
            pairs.blocked_sum(d["wall_rows"], d["n"], body, wl, oa, 3)


EMPTY_ARRAY_CASES = """
import sys, torch
import sphgraph.nodes.native_pairs as native, sphgraph.nodes.pairs as pairs
from sphgraph.nodes.rows import Rows
from sphgraph.nodes import density
assert native.extension() is not None
i = torch.zeros(4, dtype=torch.int64)
if sys.argv[1] == "geometry":          # no positions to gather from
    call = lambda: pairs.pair_geometry(torch.empty(0, 3), i, torch.rand(5, 3), i)
else:                                  # no wall samples to weigh with
    call = lambda: pairs.blocked_sum(Rows(i, 1), 1, density.WALL_POLY6, (torch.rand(4), i),
                                     (torch.empty(0), 0.1, 1.0), None)
try:
    call()
except RuntimeError as e:
    print("raised:", e)
"""


@pytest.mark.parametrize("case", ["geometry", "wall_poly6"])
def test_index_into_empty_array_raises_not_crashes(ext, case):
    """Pairs indexing an empty array: an out-of-range error, not a read through a null pointer
    (a segfault of the whole process)."""
    import subprocess
    import sys
    res = subprocess.run([sys.executable, "-c", EMPTY_ARRAY_CASES, case], capture_output=True,
                         text=True, timeout=300, env={**__import__("os").environ,
                                                      "SPHGRAPH_NATIVE": "1"})
    assert res.returncode == 0, f"rc {res.returncode}: {res.stderr[-500:]}"
    assert "raised:" in res.stdout and "out of range" in res.stdout, res.stdout + res.stderr


def pair_scales():
    return [v for mod in (density, forces, dfsph) for v in vars(mod).values()
            if isinstance(v, pairs.PairScale)]


def test_every_pair_scale_names_a_native_rule():
    assert sorted(s.native for s in pair_scales()) == sorted(native.SCALES)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("factor", [None, 0.0137])
def test_pair_scales_match_torch(ext, monkeypatch, dtype, factor):
    """Each per-pair kernel factor, native against its torch rule, bit for bit: distances
    across the support (r = 0, inside, r >= h, beyond the Verlet skin)."""
    d = random_pairs(dtype, seed=11)
    h = d["h"]
    r = torch.cat([d["r"], torch.tensor([0.0, 1e-9, h, 1.05 * h], dtype=dtype)])
    for scale in pair_scales():
        want = torch_path(monkeypatch, pairs.pair_scale, scale, r, h, factor)
        with monkeypatch.context() as m:
            m.setenv("SPHGRAPH_NATIVE", "1")
            got = native.scale(scale.native, r, h, factor)
        assert got is not None and got.dtype == dtype, scale.native
        assert want.abs().max() > 0 and (want == 0).any(), scale.native
        assert torch.equal(got, want), f"{scale.native}: max error {(got - want).abs().max():.3g}"


def test_row_offsets_are_searchsorteds(ext, monkeypatch):
    """Rows.offsets on the native path: one pass over the sorted index, the same offsets as
    torch.searchsorted (empty rows at the start, inside and at the end; no pairs at all); an
    index not sorted or out of range is left to searchsorted."""
    monkeypatch.setenv("SPHGRAPH_NATIVE", "1")
    g = torch.Generator().manual_seed(4)
    for n, p in ((1, 0), (5, 0), (40, 300), (700, 9000)):
        draws = torch.randint(3, max(n - 2, 4), (p,), generator=g).clamp_max(n - 1)
        index = torch.sort(draws).values
        want = torch.searchsorted(index, torch.arange(n + 1))
        got = native.row_offsets(index, n)
        assert got is not None and torch.equal(got, want), (n, p)
        assert torch.equal(Rows(index, n).offsets, want)
    fixed = [(torch.tensor([0, 0, 3, 3]), 6), (torch.tensor([2]), 3),      # empty rows between,
             (torch.zeros(0, dtype=torch.int64), 0), (torch.zeros(0, dtype=torch.int64), 4)]
    for index, n in fixed:                                                  # before and after
        want = torch.searchsorted(index, torch.arange(n + 1))
        assert torch.equal(native.row_offsets(index, n), want), (index, n)
    assert native.row_offsets(torch.tensor([0, 2, 1]), 3) is None        # not sorted
    assert native.row_offsets(torch.tensor([0, 1, 3]), 3) is None        # out of range
    assert native.row_offsets(torch.tensor([-1, 0]), 3) is None
    monkeypatch.setenv("SPHGRAPH_NATIVE", "0")
    assert native.row_offsets(torch.tensor([0, 1]), 3) is None           # off: searchsorted


def test_fused_dfsph_iteration_is_the_same_on_one_and_two_threads(ext, scene):  # noqa: F811
    p, b = scene
    nb = search(0.1).run(ctx(), p, b)["neighbours"]
    rho = density.summation_density(p, nb, b)
    grads = dfsph.PairGradients(p, nb, b)
    gain = 0.5 * grads.alpha(rho) / (2e-3 * 2e-3)
    g = torch.tensor([0.0, -9.81, 0.0]).expand(p.n, 3)          # expanded: not contiguous
    threads = torch.get_num_threads()
    out = []
    try:
        for t in (1, 2):
            torch.set_num_threads(t)
            r = grads.residual(p.v, rho, 2e-3, True)
            out.append((r, *grads.update(torch.zeros_like(rho), gain, r, rho, g, p.v, 2e-3)))
    finally:
        torch.set_num_threads(threads)
    assert all(torch.equal(a, b) for a, b in zip(*out))


def test_fused_dfsph_with_walls_out_of_reach_runs_without_wall_terms(ext, scene):  # noqa: F811
    """A boundary whose samples no particle reaches: no wall pairs, so the fused calls take
    the no-wall path, as the composition does."""
    p, b = scene
    far = replace(b, x=b.x + 100.0)
    nb = search(0.1).run(ctx(), p, far)["neighbours"]
    assert nb.bi.numel() == 0
    rho = density.summation_density(p, nb, far)
    grads = dfsph.PairGradients(p, nb, far)
    assert grads.fused is not None and not grads.walls
    gain = 0.5 * grads.alpha(rho) / (2e-3 * 2e-3)
    g = torch.tensor([0.0, -9.81, 0.0]).expand(p.n, 3)
    got = (grads.residual(p.v, rho, 2e-3, True),)
    got += grads.update(torch.zeros_like(rho), gain, got[0], rho, g, p.v, 2e-3)
    grads.fused = None
    want = (grads.residual(p.v, rho, 2e-3, True),)
    want += grads.update(torch.zeros_like(rho), gain, want[0], rho, g, p.v, 2e-3)
    assert all(torch.equal(a, w) for a, w in zip(got, want))


def test_fused_dfsph_kernels_check_their_arguments(ext, scene):  # noqa: F811
    p, b = scene
    nb = search(0.1).run(ctx(), p, b)["neighbours"]
    rho = density.summation_density(p, nb, b)
    grads = dfsph.PairGradients(p, nb, b)
    woff, bdx, cb, bs, br, bi, bj, psi = grads._wall_args()
    vt = p.v.t().contiguous()
    k = torch.zeros_like(rho)
    at = torch.zeros(3, p.n)

    def update(**kw):
        a = dict(off=nb.rows.offsets, dxt=grads.dx, s=grads.scales[0], j=nb.j, woff=woff,
                 bdxt=bdx, bs=bs, br=br, bi=bi, bj=bj, psi=psi, kappa=k, gain=k, r=k, rho=rho,
                 at=at, v_base=p.v)
        a.update(kw)
        return ext.dfsph_update(*a.values(), 1.0, -p.mass, 1e-6, p.support ** 2, 1.0, 1e-3)

    update()                                                   # consistent: runs
    with pytest.raises(RuntimeError, match="not as long as its offsets"):
        update(s=grads.scales[0][:-1])
    with pytest.raises(RuntimeError, match="not as long as its offsets"):
        update(br=torch.cat([br, br]))
    with pytest.raises(RuntimeError, match="offsets"):
        update(off=nb.rows.offsets[:-1])
    with pytest.raises(RuntimeError, match="one dtype"):
        update(rho=rho.double())
    with pytest.raises(RuntimeError, match="per-particle lengths"):
        update(at=torch.zeros(3, p.n - 1))
    with pytest.raises(RuntimeError, match="not as long as its offsets"):
        ext.dfsph_residual(nb.rows.offsets, grads.dx, grads.cp[:-1], nb.j, woff, bdx, cb, vt,
                           rho, 1e-3, 1000.0, True)
    with pytest.raises(RuntimeError, match="velocities"):
        ext.dfsph_residual(nb.rows.offsets, grads.dx, grads.cp, nb.j, woff, bdx, cb, vt[:, 1:],
                           rho, 1e-3, 1000.0, True)

    def solve(**kw):       # the whole solve checks what its iterations' calls do not see
        a = dict(off=nb.rows.offsets, dxt=grads.dx, cp=grads.cp, s=grads.scales[0], j=nb.j,
                 woff=woff, bdxt=bdx, cb=cb, bs=bs, br=br, bi=bi, bj=bj, psi=psi, gain=k,
                 rho=rho, at=at, v_base=p.v)
        a.update(kw)
        return ext.dfsph_solve(*a.values(), 1.0, -p.mass, 1e-6, p.support ** 2, 1.0, 1e-3,
                               1000.0, True, 0.01, 2, 5, 8.0)

    assert solve()[2] == 5              # consistent: runs (gain 0: on to max_iterations)
    with pytest.raises(RuntimeError, match=r"velocities must be \(n, 3\)"):
        solve(v_base=p.v[:, :2])
    with pytest.raises(RuntimeError, match="velocities"):
        solve(v_base=p.v[1:])
    with pytest.raises(RuntimeError, match="not as long as its offsets"):
        solve(cp=grads.cp[:-1])

    def alpha(**kw):
        a = dict(off=nb.rows.offsets, dxt=grads.dx, r=nb.r, cp=grads.cp, woff=woff, bdxt=bdx,
                 br=nb.br, cb=cb, psi=grads.psi, rho=rho)
        a.update(kw)
        return ext.dfsph_alpha(*a.values(), p.support, 1.0, 1e-12, p.mass, 1.0, 1e-9)

    assert torch.isfinite(alpha()).all()                       # consistent: runs
    with pytest.raises(RuntimeError, match="not as long as its offsets"):
        alpha(cp=grads.cp[:-1])
    with pytest.raises(RuntimeError, match="not as long as its offsets"):
        alpha(psi=grads.psi[:-1])                              # psi per wall pair
    with pytest.raises(RuntimeError, match="one dtype"):
        alpha(rho=rho.double())
