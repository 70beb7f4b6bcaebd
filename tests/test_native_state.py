"""The native whole-state kernels (nodes/native_state.cpp) against their torch compositions
(nodes/state_ops.py), bit for bit: the symplectic Euler update and the maxima the step's checks
read (squared row norms, a squared displacement, the largest absolute value), on random states
from tiny to huge magnitudes with exact zeros and -0, float32 and float64, one thread and two,
at sizes below and above a thread's share; a NaN or an infinity anywhere reaches the maximum;
tensors the kernels do not take (non-contiguous, mixed dtypes, SPHGRAPH_NATIVE=0) run the
composition; and a whole run through them is the same as through the composition."""
import math

import pytest
import torch

from sphgraph.nodes import state_ops
from sphgraph.nodes.native_build import STATE_KERNELS
from tests.helpers import bits, built


@pytest.fixture(scope="module")
def ext():
    return built(STATE_KERNELS)


def state(n: int, seed: int, dtype) -> list[torch.Tensor]:
    """Three (n, 3) tensors with values spread over many orders of magnitude, signs mixed,
    some exact +0 and -0, so that every rounding of a product and a sum is exercised."""
    g = torch.Generator().manual_seed(seed)
    out = []
    for _ in range(3):
        t = torch.randn(n, 3, generator=g, dtype=torch.float64)
        t = t * torch.pow(10.0, torch.randint(-6, 7, (n, 3), generator=g).double())
        t[torch.rand(n, 3, generator=g) < 0.03] = 0.0
        t[torch.rand(n, 3, generator=g) < 0.03] = -0.0
        out.append(t.to(dtype))
    return out


def reference_maxima(norms=(), distance=None, absolute=()):
    parts = [(t * t).sum(-1).max() for t in norms]
    if distance:
        parts.append(((distance[0] - distance[1]) ** 2).sum(-1).max())
    parts += [t.abs().max() for t in absolute]
    return torch.stack(parts).tolist()


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("n", [1, 7, 2465, 40_000])
@pytest.mark.parametrize("threads", [1, 2])
def test_maxima_are_the_compositions_bit_for_bit(ext, dtype, n, threads):
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        for seed in range(3):
            a, b, c = state(n, seed, dtype)
            got = ext.maxima([a, b], a, c, [c, a])
            want = reference_maxima((a, b), (a, c), (c, a))
            assert got == want          # the same doubles, exactly
            assert state_ops.maxima(norms=(a, b), distance=(a, c), absolute=(c, a)) == want
    finally:
        torch.set_num_threads(before)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("n", [1, 2465, 40_000])
def test_advance_is_the_composition_bit_for_bit(ext, dtype, n):
    for seed, dt in enumerate([3.1e-3, 1e-7, 0.37, 1.0 / 60.0]):
        x, v, a = state(n, seed, dtype)
        xo, vo = ext.advance(x, v, a, dt)
        v_ref = v + dt * a
        x_ref = x + dt * v_ref
        assert torch.equal(bits(vo), bits(v_ref)) and torch.equal(bits(xo), bits(x_ref))
        assert xo.dtype == dtype and not xo.data_ptr() == x.data_ptr()


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize("where", [0, 1234, 39_999])
def test_a_non_finite_value_anywhere_reaches_the_maximum(ext, bad, where):
    x, v, _ = state(40_000, 7, torch.float32)
    v[where, 1] = bad
    x[where, 2] = bad
    speed2, big = state_ops.maxima(norms=(v,), absolute=(x,))
    d2, = state_ops.maxima(distance=(x, v))
    for got in (speed2, big, d2):
        assert not math.isfinite(got)
    want = reference_maxima((v,), None, (x,))
    assert [math.isnan(g) for g in (speed2, big)] == [math.isnan(w) for w in want]


def test_what_the_kernels_do_not_take_runs_the_composition(ext, monkeypatch):
    x, v, a = state(500, 3, torch.float32)
    expanded = torch.tensor([0.0, -9.81, 0.0]).expand(500, 3)     # gravity's accel: a view
    assert state_ops._native((x, v, expanded)) is None
    assert state_ops._native((x, v.double())) is None
    xs, vs = state_ops.advance(x, v, expanded, 1e-3)          # the composition, on the view
    xn, vn = ext.advance(x, v, expanded.contiguous(), 1e-3)   # the kernel, on a copy
    assert torch.equal(bits(xs), bits(xn)) and torch.equal(bits(vs), bits(vn))
    assert state_ops._native((x, v, a)) is not None
    monkeypatch.setenv("SPHGRAPH_NATIVE", "0")
    assert state_ops._native((x, v, a)) is None
    assert state_ops.maxima(norms=(v,), absolute=(x,)) == reference_maxima((v,), None, (x,))


def test_bad_shapes_are_refused_with_the_argument_named(ext):
    x, v, _ = state(10, 1, torch.float32)
    with pytest.raises(RuntimeError, match="maxima: \\(N, 3\\)"):
        ext.maxima([x, v[:5]], None, None, [])
    with pytest.raises(RuntimeError, match="both distance tensors or none"):
        ext.maxima([], x, None, [])
    with pytest.raises(RuntimeError, match="v: a CPU tensor"):
        ext.advance(x, v.double(), v, 1e-3)


def test_a_run_through_the_kernels_is_the_composition_run(ext, monkeypatch):
    """The splash preview's first steps with the whole-state kernels and with their torch
    compositions (every other native kernel on in both): the same state, bit for bit."""
    from sphgraph.runtime.session import run_graph
    from tests.golden_runs import GRAPHS

    def final(native: bool):
        if not native:
            monkeypatch.setattr(state_ops, "_native", lambda tensors: None)
        result = run_graph(GRAPHS / "splash_preview.json", until=0.03, progress=False)
        monkeypatch.undo()
        p = result.state["fluid"]
        return p.x.clone(), p.v.clone(), result.steps

    used = []
    real = state_ops._native

    def counted(tensors):
        ext = real(tensors)
        used.append(ext is not None)
        return ext

    monkeypatch.setattr(state_ops, "_native", counted)
    xa, va, na = final(True)
    assert used and all(used)               # every call of the run went through the kernels
    xb, vb, nb = final(False)
    assert na == nb > 5
    assert torch.equal(bits(xa), bits(xb)) and torch.equal(bits(va), bits(vb))
