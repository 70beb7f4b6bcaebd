"""Box obstacles: their samples complete a fluid particle's neighbourhood like the walls do, the
integrator keeps every particle out of them at any speed (against the exact geometry of a
straight path), and the boundary node catches bad set-ups."""
import math

import pytest
import torch

from sphgraph.nodes.boundary import BoxObstacle, box_solid_samples
from sphgraph.nodes.density import summation_density
from sphgraph.nodes.errors import NodeError
from sphgraph.nodes.neighbours import NeighbourSearch
from sphgraph.nodes.solids import BoxContainer, BoxSolid
from tests.helpers import ctx, fluid_box, neighbours, tank

RHO0 = 1000.0
S = 0.01


def obstacle(boundary, particles, lo, hi):
    node = BoxObstacle("block", BoxObstacle.Params(lo=lo, hi=hi))
    return node.run(ctx(), boundary=boundary, particles=particles)["boundary"]


def test_samples_fill_the_shell_of_the_box_on_its_lattice():
    x, vol = box_solid_samples((0.0, 0.0, 0.0), (0.08, 0.06, 0.1), S, 2)
    n = (8, 6, 10)
    inner = (8 - 4) * (6 - 4) * (10 - 4)
    assert x.shape[0] == n[0] * n[1] * n[2] - inner
    assert vol == pytest.approx(S ** 3)
    assert bool(((x > 0) & (x < torch.tensor([0.08, 0.06, 0.1], dtype=x.dtype))).all())
    # every sample is a cell centre, at most two cells deep
    depth = torch.minimum(x, torch.tensor([0.08, 0.06, 0.1], dtype=x.dtype) - x).min(-1).values
    assert float(depth.max()) == pytest.approx(1.5 * S)


def test_fluid_against_an_obstacle_has_the_rest_density():
    # water filling a tank around a block standing on its floor: a particle next to the block's
    # faces has the same summation density as an interior one
    p = fluid_box((0, 0, 0), (0.12, 0.1, 0.1), S)
    lo, hi = (0.04, 0.0, 0.03), (0.08, 0.05, 0.07)
    keep = BoxSolid(lo, hi).signed_distance(p.x.double()) > 0
    from dataclasses import replace
    p = replace(p, x=p.x[keep], v=p.v[keep], ids=torch.arange(int(keep.sum())))
    b = obstacle(tank(p, (0, 0, 0), (0.12, 0.3, 0.1)), p, lo, hi)
    rho = summation_density(p, neighbours(p, b), b)
    below_surface = p.x[:, 1] < 0.1 - 2 * S
    assert torch.allclose(rho[below_surface], torch.full_like(rho[below_surface], RHO0), rtol=1e-4)
    near = BoxSolid(lo, hi).signed_distance(p.x.double()) < S
    assert int((near & below_surface).sum()) > 40


def test_obstacles_chain_into_one_boundary_without_double_samples():
    p = fluid_box((0.0, 0.0, 0.0), (0.03, 0.03, 0.03), S)
    t = tank(p, (0, 0, 0), (0.3, 0.2, 0.1))
    a = obstacle(t, p, (0.1, 0.0, 0.0), (0.15, 0.05, 0.1))
    ab = obstacle(a, p, (0.13, 0.0, 0.0), (0.2, 0.04, 0.1))     # overlaps the first
    assert len(ab.solids) == 3 and isinstance(ab.solids[0], BoxContainer)
    added_a = a.x.shape[0] - t.x.shape[0]
    added_b = ab.x.shape[0] - a.x.shape[0]
    alone = box_solid_samples((0.13, 0.0, 0.0), (0.2, 0.04, 0.1), S, 2)[0]
    in_first = BoxSolid((0.1, 0.0, 0.0), (0.15, 0.05, 0.1)).signed_distance(alone) < 0
    assert added_a > 0 and added_b == alone.shape[0] - int(in_first.sum()) > 0
    assert torch.equal(ab.x[: a.x.shape[0]], a.x) and ab.psi.shape[0] == ab.x.shape[0]
    assert ab.index is not None and ab.index is not a.index


def test_bad_obstacles_are_clear_errors():
    p = fluid_box((0.0, 0.0, 0.0), (0.05, 0.05, 0.05), S)
    t = tank(p, (0, 0, 0), (0.3, 0.2, 0.1))
    with pytest.raises(NodeError, match="start inside the obstacle"):
        obstacle(t, p, (0.02, 0.0, 0.0), (0.1, 0.05, 0.1))
    with pytest.raises(NodeError, match="not inside the tank"):
        obstacle(t, p, (0.2, 0.0, 0.0), (0.4, 0.05, 0.1))
    with pytest.raises(NodeError, match="thinner than one particle spacing"):
        obstacle(t, p, (0.2, 0.0, 0.0), (0.205, 0.05, 0.1))


def brute_signed_distance(box, x):
    """Distance to the surface by sampling the six faces densely (an independent oracle)."""
    lo, hi = torch.tensor(box.lo, dtype=torch.float64), torch.tensor(box.hi, dtype=torch.float64)
    u = torch.linspace(0, 1, 101, dtype=torch.float64)
    pts = []
    for axis in range(3):
        a, b = [k for k in range(3) if k != axis]
        ua, ub = torch.meshgrid(u, u, indexing="ij")
        for side in (lo, hi):
            f = torch.empty(ua.numel(), 3, dtype=torch.float64)
            f[:, axis] = side[axis]
            f[:, a] = lo[a] + ua.flatten() * (hi[a] - lo[a])
            f[:, b] = lo[b] + ub.flatten() * (hi[b] - lo[b])
            pts.append(f)
    pts = torch.cat(pts)
    d = torch.cdist(x, pts).min(1).values
    inside = ((x > lo) & (x < hi)).all(-1)
    return torch.where(inside, -d, d)


def test_signed_distance_against_a_brute_force_oracle():
    box = BoxSolid((0.1, 0.0, 0.2), (0.3, 0.1, 0.5))
    g = torch.Generator().manual_seed(0)
    x = torch.rand(300, 3, generator=g, dtype=torch.float64) * 0.7 - 0.1
    assert torch.allclose(box.signed_distance(x), brute_signed_distance(box, x), atol=3e-3)


@pytest.mark.parametrize("speed", [0.5, 50.0, 5000.0])
def test_no_path_enters_the_obstacle_at_any_speed(speed):
    # particles from random places outside, each moving in a random direction for one step;
    # the step may be far longer than the box (tunnelling through it)
    box = BoxSolid((0.4, 0.0, 0.3), (0.56, 0.16, 0.7))
    g = torch.Generator().manual_seed(1)
    # starts outside, near the box (within 2 cm) and far from it
    x0 = torch.rand(4000, 3, generator=g) * torch.tensor([0.2, 0.2, 0.44]) \
        + torch.tensor([0.38, 0.0, 0.28])
    x0 = torch.cat([x0, torch.rand(1000, 3, generator=g) * torch.tensor([1.0, 0.5, 1.0])])
    x0 = x0[box.signed_distance(x0.double()) > 0.001]
    d = torch.nn.functional.normalize(torch.randn(x0.shape, generator=g), dim=-1)
    v = d * speed
    dt = 0.01
    x1 = x0 + dt * v
    margin = 1e-4
    x, vout = box.collide(x0, x1, v, margin)
    assert float(box.signed_distance(x.double()).min()) >= margin - 1e-6
    # exactly the paths that cross the grown box were stopped, at their entry point
    lo = torch.tensor(box.lo) - margin
    hi = torch.tensor(box.hi) + margin
    # the oracle samples each path densely where it passes within the box's bounding sphere
    centre, radius = (lo + hi) / 2, float((hi - lo).norm()) / 2 + 1e-3
    d64, o64 = (x1 - x0).double(), (x0 - centre).double()
    qa, qb = (d64 * d64).sum(-1), 2 * (o64 * d64).sum(-1)
    disc = (qb * qb - 4 * qa * ((o64 * o64).sum(-1) - radius ** 2)).clamp_min(0).sqrt()
    t0 = ((-qb - disc) / (2 * qa)).clamp(0, 1)
    t1 = ((-qb + disc) / (2 * qa)).clamp(0, 1)
    u = torch.linspace(0, 1, 1001, dtype=torch.float64)
    samples = (t0[:, None] + u[None, :] * (t1 - t0)[:, None])
    path = (x0.double()[:, None, :] + samples[:, :, None] * d64[:, None, :]).float()
    crosses = ((path > lo) & (path < hi)).all(-1).any(1)
    stopped = (x != x1).any(-1)
    assert torch.equal(stopped, crosses) or int((stopped ^ crosses).sum()) <= 2  # grazing paths
    e = stopped.nonzero().squeeze(1)
    assert e.numel() > 20
    on_face = ((x[e] - lo).abs() < 1e-5) | ((x[e] - hi).abs() < 1e-5)
    assert bool(on_face.any(-1).all())
    # the stopped point lies on the path, before the first sampled point inside
    c = (stopped & crosses).nonzero().squeeze(1)
    t = ((x[c] - x0[c]) * (x1[c] - x0[c])).sum(-1) / ((x1[c] - x0[c]) ** 2).sum(-1)
    k = ((path[c] > lo) & (path[c] < hi)).all(-1).float().argmax(1)
    first = samples[c].gather(1, k[:, None]).squeeze(1)
    assert bool((t <= first + 1e-6 + 2e-3 / speed).all())
    # the velocity keeps no component into the face it stopped on
    normal = torch.zeros_like(x[e])
    for axis in range(3):
        normal[:, axis] = torch.where((x[e, axis] - lo[axis]).abs() < 1e-5, -1.0,
                                      torch.where((x[e, axis] - hi[axis]).abs() < 1e-5, 1.0, 0.0))
    assert float((vout[e] * normal).sum(-1).min()) >= -1e-6 * speed
    # the others are untouched
    free = ~stopped
    assert torch.equal(x[free], x1[free]) and torch.equal(vout[free], v[free])


def test_a_particle_inside_leaves_by_the_nearest_face():
    box = BoxSolid((0.0, 0.0, 0.0), (1.0, 1.0, 1.0))
    x0 = torch.tensor([[0.5, 0.9, 0.5], [0.05, 0.5, 0.5]])
    v = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0]])
    x, vout = box.collide(x0, x0 + 0.01 * v, v, 0.001)
    assert x[0].tolist() == pytest.approx([0.5, 1.001, 0.5])
    assert x[1].tolist() == pytest.approx([-0.001, 0.5, 0.5])
    assert vout.tolist() == [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]


def test_the_container_clamps_as_the_tank_always_did():
    box = BoxContainer((0.0, 0.0, 0.0), (1.0, 1.0, 1.0))
    x = torch.tensor([[1.2, 0.5, -0.3], [0.5, 0.5, 0.5]])
    v = torch.tensor([[2.0, 1.0, -1.0], [2.0, 1.0, -1.0]])
    xo, vo = box.collide(x, x, v, 0.01)
    assert xo.tolist()[0] == pytest.approx([0.99, 0.5, 0.01])
    assert vo.tolist() == [[0.0, 1.0, 0.0], [2.0, 1.0, -1.0]]
    assert math.isclose(float(box.signed_distance(torch.tensor([[0.2, 0.5, 0.5]]))), 0.2,
                        rel_tol=1e-6)


def test_the_walls_cell_index_is_built_only_for_the_search_that_queries_it():
    """The tank and its obstacles leave the walls' cell index unbuilt: the native search keeps
    its own sorted walls and never asks for it; the cell-list search within the kernel support
    builds it at its first query, keeps it, and finds the native search's pairs."""
    p = fluid_box((0.0, 0.0, 0.0), (0.1, 0.05, 0.09), S)
    b = obstacle(tank(p, (0, 0, 0), (0.3, 0.2, 0.1)), p, (0.15, 0.0, 0.0), (0.2, 0.05, 0.1))
    assert "index" not in vars(b) and b.support == p.support

    def search(backend):
        node = NeighbourSearch("nb", NeighbourSearch.Params(backend=backend, skin=0.0))
        return node.run(ctx(), p, b)["neighbours"]

    native = search("native")
    assert "index" not in vars(b) and native.bi.numel() > 0
    cells = search("cell_list")
    index = vars(b).get("index")
    assert index is not None and index.radius == p.support and index.num_sources == b.x.shape[0]
    assert torch.equal(native.bi, cells.bi) and torch.equal(native.bj, cells.bj)
    search("cell_list")
    assert b.index is index
