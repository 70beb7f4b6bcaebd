"""emit.fluid_box with ``fill: exact`` fills its box to the faces at any spacing: per axis the
nearest whole number of cells, stretched; the mass makes the summation density rho0 on that
lattice; the fluid a particle stands for (``cell_side``) is the stretched cell's volume, which
``sphgraph compare`` and the guide grid deposit, so a coarse and a fine lattice of one box are
the same fluid. ``fill: lattice`` (the default) is unchanged."""
import math

import pytest
import torch

from sphgraph.nodes.boundary import lattice_scale
from sphgraph.nodes.control.guide_grid import GuideGrid
from sphgraph.nodes.emitters import FluidBox, Merge, lattice_mass
from sphgraph.nodes.errors import NodeError
from sphgraph.nodes.kernels import poly6
from sphgraph.runtime.compare import OccupancyGrid, field_distance
from sphgraph.runtime.compare.scene import StoredScene
from tests.helpers import ctx, fluid_box

LO, HI = (1.992, 0.0, 0.0), (3.22, 0.55, 1.0)    # SPHERIC Test 2's water column
LEVELS = (1 / 22, 1 / 31, 0.025)


@pytest.mark.parametrize("s", LEVELS + (0.07,))
def test_the_exact_lattice_reaches_the_faces_with_the_nearest_whole_cells(s):
    p = fluid_box(LO, HI, s, fill="exact")
    x = p.x.double()
    counts = [round((b - a) / s) for a, b in zip(LO, HI)]
    assert p.n == math.prod(counts) == FluidBox.count(FluidBox.Params(lo=LO, hi=HI, fill="exact"),
                                                      s)
    for axis, (a, b, n) in enumerate(zip(LO, HI, counts)):
        pitch = (b - a) / n
        assert abs(pitch - s) <= 0.5 * s / n + 1e-12          # stretched by at most s/2 over L
        values = torch.unique(torch.round(x[:, axis] / 1e-6)) * 1e-6
        assert len(values) == n
        # cell-centred: half a pitch inside each face, a pitch apart
        assert float(values.min()) == pytest.approx(a + 0.5 * pitch, abs=2e-6)
        assert float(values.max()) == pytest.approx(b - 0.5 * pitch, abs=2e-6)
    # the cells hold the box's volume exactly
    assert p.n * p.cell_side ** 3 == pytest.approx(math.prod(b - a for a, b in zip(LO, HI)),
                                                   rel=1e-9)


@pytest.mark.parametrize("s", LEVELS)
def test_the_mass_makes_an_inner_particle_s_summation_density_rho0(s):
    p = fluid_box(LO, HI, s, fill="exact")
    x = p.x.double()
    centre = x.mean(0)
    i = int(((x - centre) ** 2).sum(-1).argmin())
    r2 = ((x - x[i]) ** 2).sum(-1)
    rho = p.mass * float(poly6(r2, p.support).sum())       # every particle, brute force
    assert rho == pytest.approx(1000.0, rel=1e-5)
    # the plain lattice mass would be off by the stretch
    plain = lattice_mass(s, p.support, 1000.0) * float(poly6(r2, p.support).sum())
    if p.cell_side != pytest.approx(s, rel=1e-4):
        assert abs(plain / 1000.0 - 1.0) > 1e-3
    # the walls keep the cubic lattice's correction, not the stretched mass
    assert lattice_scale(p) == lattice_mass(s, p.support, 1000.0) / (1000.0 * s ** 3)


def test_the_default_lattice_fill_is_the_cubic_lattice_unchanged():
    s = 1 / 22
    p = fluid_box(LO, HI, s)
    assert p.cell is None and p.cell_side == s
    assert p.mass == lattice_mass(s, 2 * s, 1000.0)
    assert p.n == math.prod(math.floor((b - a) / s + 1e-6) for a, b in zip(LO, HI))
    assert float(p.x[:, 1].max()) == pytest.approx(11.5 * s, abs=1e-6)   # 12 layers: 0.5455 m
    # a spacing that divides the box: both fills are the same particles
    a = fluid_box((0, 0, 0), (0.2, 0.1, 0.06), 0.01)
    b = fluid_box((0, 0, 0), (0.2, 0.1, 0.06), 0.01, fill="exact")
    assert torch.equal(a.x, b.x) and a.mass == b.mass and b.cell is None


def test_merging_boxes_of_different_stretch_is_a_one_line_error():
    s = 1 / 22
    a = fluid_box(LO, HI, s, fill="exact")
    same = fluid_box((0.0, 0.0, 0.0), (1.228, 0.55, 1.0), s, fill="exact")
    merged = Merge("fluid", Merge.Params()).run(ctx(), [a, same])["particles"]
    assert merged.n == 2 * a.n and merged.cell_side == a.cell_side
    other = fluid_box((0.0, 0.0, 0.0), (0.5, 0.3, 1.0), s, fill="exact")
    with pytest.raises(NodeError, match="fluid.*differ in mass"):
        Merge("fluid", Merge.Params()).run(ctx(), [a, other])


def box_fields(fill):
    """The compare's occupancy field of the column at the LR and HR spacings, each particle
    deposited as the fluid it stands for."""
    grid = OccupancyGrid((0, 0, 0), (3.22, 1, 1), LEVELS[0], 0.5 * LEVELS[0])
    walls = ((0, 0, 0), (3.22, 1, 1))
    out = []
    for s in LEVELS[:2]:
        p = fluid_box(LO, HI, s, fill=fill)
        v = p.cell_side ** 3
        out.append(grid.field(p.x.numpy(), v, p.cell_side, walls))
    return out


def test_a_coarse_and_a_fine_exact_lattice_are_the_same_fluid():
    lr, hr = box_fields("exact")
    assert field_distance(lr, hr) < 0.001
    lr, hr = box_fields("lattice")      # 12 layers of 1/22 m against 17 of 1/31 m
    assert field_distance(lr, hr) > 0.005


def test_the_guide_grid_sees_the_same_fluid_at_both_spacings():
    c = LEVELS[0]
    grid = GuideGrid((-4 * c, -4 * c, -4 * c), c, (int(3.22 / c) + 9, int(0.8 / c) + 9, 31), c,
                     walls=((0.0, 0.0, 0.0), (3.22, 1.0, 1.0)))
    phis = []
    for s in LEVELS[:2]:
        p = fluid_box(LO, HI, s, fill="exact")
        phis.append(grid.fields(p.x, p.v, p.cell_side)[0].double())
    lr, hr = phis
    assert float((lr - hr).abs().sum() / lr.sum()) < 0.002
    assert float(lr.max()) == pytest.approx(1.0, abs=2e-3)     # full inside, not 0.99


def test_compare_reads_the_particle_volume_from_the_stored_graph():
    graph = {"schema_version": 1, "name": "g", "nodes": [
        {"id": "res", "type": "param.resolution",
         "params": {"level": "low", "low": 1 / 22, "medium": 1 / 31, "high": 0.025}},
        {"id": "column", "type": "emit.fluid_box",
         "params": {"lo": list(LO), "hi": list(HI), "fill": "exact"}}],
        "edges": [{"from": "res.spacing", "to": "column.spacing"}]}
    scene = StoredScene.read(graph)
    p = fluid_box(LO, HI, 1 / 22, fill="exact")
    assert scene.spacing() == pytest.approx(1 / 22)
    assert scene.particle_volume() == pytest.approx(p.cell_side ** 3, rel=1e-9)
    graph["nodes"][1]["params"]["fill"] = "lattice"
    assert StoredScene.read(graph).particle_volume() == pytest.approx((1 / 22) ** 3, rel=1e-12)
