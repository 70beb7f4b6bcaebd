"""The native box-collision kernels (nodes/native_solids.cpp) against their torch bodies, bit for
bit (the same operations in the same precision, compared as bit patterns, so that even the sign
of a zero must agree; a NaN made from NaN or infinite velocities may differ in sign or payload,
and the integrator stops a run at such a step: not compared): the obstacle's slab test on
paths that enter, graze, tunnel through, start inside, stay inside or stop on a face, with
exact zeros and -0 among the velocities and steps along single axes; the tank's clamp with
points on, inside and beyond every face; float32 and float64; one thread and two; a whole
obstacle run with and without them; and SPHGRAPH_NATIVE=0 runs the torch bodies."""
import pytest
import torch

from sphgraph.nodes import solids
from sphgraph.nodes.native_build import SOLID_KERNELS
from tests.helpers import bits, built
from sphgraph.nodes.solids import BoxContainer, BoxSolid, clamp_to_box, clamp_to_box_torch


@pytest.fixture(scope="module")
def ext():
    return built(SOLID_KERNELS)


def same_bits(a, b):
    return all(torch.equal(bits(p), bits(q)) for p, q in zip(a, b))


BOX = BoxSolid((0.4, 0.0, 0.3), (0.56, 0.16, 0.7))


def paths(n: int, seed: int, dtype) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(x_old, x, v) of every kind of step near BOX: random starts in and around it, steps from
    tiny to much longer than the box, some along one axis only (exact zeros in the step), some
    of zero length, starts and ends exactly on a grown face, velocities with +0 and -0."""
    g = torch.Generator().manual_seed(seed)
    lo, hi = torch.tensor(BOX.lo), torch.tensor(BOX.hi)
    x0 = lo - 0.1 + torch.rand(n, 3, generator=g) * (hi - lo + 0.2)
    scale = torch.tensor([1e-4, 1e-2, 0.1, 1.0])[torch.randint(0, 4, (n,), generator=g)]
    d = torch.randn(n, 3, generator=g) * scale[:, None]
    axis_only = torch.rand(n, generator=g) < 0.2
    keep = torch.nn.functional.one_hot(torch.randint(0, 3, (n,), generator=g), 3).bool()
    d = torch.where(axis_only[:, None] & ~keep, torch.zeros_like(d), d)
    d[torch.rand(n, generator=g) < 0.03] = 0.0
    x1 = x0 + d
    # some ends exactly on the grown box's faces (margin 1e-3), some starts too
    on = torch.rand(n, generator=g) < 0.05
    face = torch.randint(0, 3, (n,), generator=g)
    rows = on.nonzero().squeeze(1)
    x1[rows, face[rows]] = (lo - 1e-3)[face[rows]]
    x0[rows[::2], face[rows[::2]]] = (hi + 1e-3)[face[rows[::2]]]
    v = torch.randn(n, 3, generator=g)
    v[torch.rand(n, 3, generator=g) < 0.05] = 0.0
    v[torch.rand(n, 3, generator=g) < 0.05] = -0.0
    return x0.to(dtype), x1.to(dtype), v.to(dtype)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_obstacle_kernel_is_the_torch_body_bit_for_bit(ext, dtype, seed):
    x0, x1, v = paths(20_000, seed, dtype)
    assert solids.native_kernels(x0, x1, v) is ext       # the native path is what runs
    margin = 1e-3
    native = BOX.collide(x0, x1, v, margin)
    torch_body = BOX.collide_torch(x0, x1, v, margin)
    assert same_bits(native, torch_body)
    # every kind of case occurred: stopped on entry, pushed out from inside, left alone
    moved = (native[0] != x1).any(-1)
    inside_old = ((x0 > torch.tensor(BOX.lo, dtype=dtype) - margin)
                  & (x0 < torch.tensor(BOX.hi, dtype=dtype) + margin)).all(-1)
    assert int((moved & ~inside_old).sum()) > 100 and int((moved & inside_old).sum()) > 100
    assert int((~moved).sum()) > 1000


def test_the_tank_kernel_is_the_torch_body_bit_for_bit(ext):
    g = torch.Generator().manual_seed(3)
    for dtype in (torch.float32, torch.float64):
        lo = torch.tensor([0.0, 0.0, 0.0], dtype=dtype) + 1e-3
        hi = torch.tensor([3.22, 1.0, 1.0], dtype=dtype) - 1e-3
        x = (torch.rand(30_000, 3, generator=g) * 3.6 - 0.2).to(dtype)
        x[::7, 0] = lo[0]                      # on a face: left as it is
        x[1::7, 2] = hi[2]
        x[2::11] = float("nan")
        v = torch.randn(30_000, 3, generator=g).to(dtype)
        v[::5, 1] = -0.0
        v[1::5, 0] = 0.0
        assert same_bits(clamp_to_box(x, v, lo, hi), clamp_to_box_torch(x, v, lo, hi))
        tank = BoxContainer((0.0, 0.0, 0.0), (3.22, 1.0, 1.0))
        out = tank.collide(x, x, v, 1e-3)
        assert same_bits(out, clamp_to_box_torch(x, v, lo, hi))


def test_the_kernels_give_the_same_bits_at_any_thread_count(ext):
    x0, x1, v = paths(50_000, 4, torch.float32)
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = BOX.collide(x0, x1, v, 1e-3)
        torch.set_num_threads(2)
        two = BOX.collide(x0, x1, v, 1e-3)
    finally:
        torch.set_num_threads(threads)
    assert same_bits(one, two)


def test_native_off_runs_the_torch_bodies(monkeypatch, ext):
    monkeypatch.setenv("SPHGRAPH_NATIVE", "0")
    assert solids.native_kernels(torch.zeros(2, 3)) is None
    monkeypatch.setenv("SPHGRAPH_NATIVE", "1")
    assert solids.native_kernels(torch.zeros(2, 3)) is ext
    # integers or mixed dtypes: the torch bodies, which check their own arguments
    assert solids.native_kernels(torch.zeros(2, 3, dtype=torch.int64)) is None
    assert solids.native_kernels(torch.zeros(2, 3), torch.zeros(2, 3, dtype=torch.float64)) is None


def test_the_kernels_check_their_arguments(ext):
    x = torch.zeros(4, 3)
    with pytest.raises(RuntimeError, match=r"\(N, 3\)"):
        ext.box_solid_collide(torch.zeros(4, 2), torch.zeros(4, 2), torch.zeros(4, 2),
                              torch.zeros(3), torch.ones(3))
    with pytest.raises(RuntimeError, match="dtype"):
        ext.clamp_to_box(x, x, torch.zeros(3, dtype=torch.float64), torch.ones(3))
    with pytest.raises(RuntimeError, match="three values"):
        ext.clamp_to_box(x, x, torch.zeros(2), torch.ones(2))


def test_an_obstacle_run_is_the_same_with_and_without_the_kernels(monkeypatch, ext):
    """The obstacle dam break at its low level over the surge's first impact (0.6 s, both
    solids stopping particles): the particles bit for bit."""
    from sphgraph.runtime.session import run_graph
    collide = BoxSolid.collide

    def final(native: bool):
        stopped = []

        def counted(self, x_old, x, v, margin):
            out = collide(self, x_old, x, v, margin)
            stopped.append(int((out[0] != x).any(-1).sum()))
            return out
        monkeypatch.setattr(BoxSolid, "collide", counted)
        if not native:
            monkeypatch.setattr(solids, "native_kernels", lambda *t: None)
        result = run_graph("graphs/dam_break_obstacle.json", sets=["res.level=low"], until=0.6,
                           progress=False)
        monkeypatch.undo()
        return result.state["fluid"], sum(stopped)
    (a, stopped_a), (b, stopped_b) = final(True), final(False)
    assert stopped_a == stopped_b > 20
    assert same_bits((a.x, a.v), (b.x, b.v))


def test_the_cached_corners_keep_each_directions_arithmetic():
    """The box corners are made once per box, margin, direction, dtype and device
    (solids._box_tensors); each entry holds what the per-step arithmetic gave: a -0.0 corner
    moved inward by 0.0 (lo + 0.0) is +0.0, outward (lo - 0.0) stays -0.0, and a margin of
    -0.0 is not the entry of 0.0."""
    like = torch.zeros(1, 3)
    lo, hi = (-0.0, 0.0, -0.0), (1.0, -0.0, 2.0)
    for margin in (0.0, -0.0, 1e-3):
        for inward in (False, True):
            got = solids._box_tensors(lo, hi, like, margin, inward=inward)
            lo_t, hi_t = torch.tensor(lo), torch.tensor(hi)
            want = (lo_t + margin, hi_t - margin) if inward else (lo_t - margin, hi_t + margin)
            assert same_bits(got, want), (margin, inward)
            assert solids._box_tensors(lo, hi, like, margin, inward=inward)[0] is got[0]
    raw = solids._box_tensors(lo, hi, like)
    assert same_bits(raw, (torch.tensor(lo), torch.tensor(hi)))
