"""Incompressible pressure solvers swapped into the shipped graphs by the solver node alone:
hydrostatic pressure against rho0 g (H - y), the solver's own tolerance, containment."""

import pytest
import torch

from sphgraph.graph.loader import load_graph
from sphgraph.nodes.density import summation_density
from sphgraph.nodes.forces import Gravity
from sphgraph.runtime.mcap_read import read_messages
from sphgraph.runtime.session import default_registry, prepare, run_graph
from tests.helpers import ctx, fluid_box, neighbours, resolved, tank

G = 9.81
SWAPPED = {  # swapped graph -> (its twin, its twin's solver, solver type)
    "dam_break_pcisph.json": ("dam_break.json", "solver.wcsph", "solver.pcisph"),
    "splash_pcisph.json": ("splash.json", "solver.dfsph", "solver.pcisph"),
    "dam_break_dfsph.json": ("dam_break.json", "solver.wcsph", "solver.dfsph"),
}
INCOMPRESSIBLE = ["solver.pcisph", "solver.dfsph"]
# the hydrostatic run takes the incompressible solver's larger step (its own parameter, the only
# change) so that it settles in a hundred-odd steps
HYDROSTATIC_PARAMS = {"max_dt": 5e-3}
# relative tolerance on the settled pressure's slope, floor value and mean against
# rho0 g (H - y) (docs/validation.md has the measured values)
PRESSURE_TOLERANCE = 0.03


def swapped_graph(path, solver_type, params=None):
    """The graph at ``path`` with its solver node's type (and params) replaced, nothing else."""
    spec = load_graph(path)
    node = next(n for n in spec.nodes if n.id == "solver")
    node.type, node.params = solver_type, dict(params or {})
    return spec


def stats(mcap):
    return [m for _, _, m in read_messages(mcap, "/solver/stats")]


@pytest.mark.parametrize("solver_type", INCOMPRESSIBLE)
def test_hydrostatic_tank_with_incompressible_solver(graphs_dir, tmp_path, solver_type):
    from sphgraph.runtime.bench.accuracy import (Recorder, floor_area, hydrostatic_errors,
                                                 sensor_errors)
    prep = prepare(swapped_graph(graphs_dir / "hydrostatic.json", solver_type, HYDROSTATIC_PARAMS))
    rec = Recorder(average_from=1.0)
    res = run_graph(None, prepared=prep, out=tmp_path, until=1.6, progress=False,
                    on_node=rec.on_node)
    p = res.state["fluid"]
    s = p.spacing
    eta = prep.plan.graph.nodes["solver"].params.eta
    log = stats(tmp_path / "run.mcap")
    # one message per step, and one at the final state, whose frame logs the solver's pressure
    assert len(log) == res.steps + 1 and log[-1]["time"] == pytest.approx(1.6)
    # every step ends under the solver's tolerance (the mean compression error it tests)
    assert max(m["mean_density_error"] for m in log) < eta
    # the step is far above the acoustic limit of WCSPH (0.4 s / 15 m/s here)
    assert max(m["dt"] for m in log) > 5 * 0.4 * s / 15.0
    # at rest, and the column keeps its height to within one spacing
    surface = float(p.x[:, 1].max()) + 0.5 * s
    assert float(p.v.norm(dim=-1).mean()) < 0.03
    assert 0.1 - s < surface < 0.1 + 0.5 * s
    # the solver's pressure at the settled state, averaged over the last 0.6 s, is
    # rho0 g (H - y) below two kernel supports, H the water's depth: the fitted line's slope
    # and floor value within 3 % (6-8 % before the pressure gradient's lattice normalisation)
    x, pressure = rec.averaged()
    e = hydrostatic_errors(p, pressure, x=x, floor_area=floor_area(prep))
    assert abs(e["pressure_slope_error"]) < PRESSURE_TOLERANCE
    assert abs(e["pressure_floor_error"]) < PRESSURE_TOLERANCE
    assert abs(e["pressure_bias"]) < PRESSURE_TOLERANCE
    # read by pressure sensors (probe.pressure's interpolation) on 3 x 3 vertical lines, the
    # settled pressure is rho0 g (H - y) within 3 % RMS (measured 0.7 % PCISPH, 1.2 % DFSPH;
    # each particle's own pressure scatters by 5-6 %, docs/validation.md)
    read = sensor_errors(p, pressure, e["depth"], x=x)
    assert read["sensors"] >= 50 and read["sensor_error"] < PRESSURE_TOLERANCE


def _one_step(solver_type, **params):
    """One solver step on a resting column in a tank (a full neighbourhood, gravity only)."""
    cls = default_registry().get(solver_type)
    p = fluid_box((0, 0, 0), (0.1, 0.1, 0.05), 0.01)
    b = tank(p, (0, 0, 0), (0.3, 0.2, 0.05))
    nb = neighbours(p, b)
    rho = summation_density(p, nb, b)
    node = cls("solver", cls.Params(**params))
    c = ctx()
    node.setup(c)
    g = Gravity("g", Gravity.Params()).run(c, p)["accel"]
    node.run(c, p, nb, rho, [g], b)
    return node.stats.last, node.params


@pytest.mark.parametrize("solver_type", INCOMPRESSIBLE)
def test_iterations_stop_at_the_tolerance(solver_type):
    loose, q = _one_step(solver_type, eta=0.5)
    assert loose["iterations"] == q.min_iterations      # already under eta: the minimum
    assert loose["mean_density_error"] < 0.5
    tight, q = _one_step(solver_type, eta=1e-9, max_iterations=7)
    assert tight["iterations"] == 7                     # never reached: the maximum
    usual, q = _one_step(solver_type, min_iterations=1)
    assert q.min_iterations <= usual["iterations"] <= q.max_iterations
    if usual["iterations"] < q.max_iterations:
        assert usual["mean_density_error"] < q.eta
    assert usual["max_density_error"] >= usual["mean_density_error"]


@pytest.mark.parametrize("name", [n for n in SWAPPED if n.startswith("dam_break")])
def test_swapped_dam_break_keeps_every_particle_in_the_tank(graphs_dir, tmp_path, name):
    res = run_graph(graphs_dir / name, out=tmp_path, until=0.05, progress=False)
    p = res.state["fluid"]
    lo, hi = torch.tensor([0.0, 0.0, 0.0]), torch.tensor([0.6, 0.4, 0.05])
    assert bool(((p.x >= lo) & (p.x <= hi)).all())
    assert torch.isfinite(p.x).all() and torch.isfinite(p.v).all()
    log = stats(tmp_path / "run.mcap")
    assert len(log) == res.steps and log[-1]["time"] < 0.05
    assert abs(res.time - 0.05) < 1e-9          # landed on the requested time


@pytest.mark.parametrize("name", sorted(SWAPPED))
def test_swapped_graph_differs_from_its_twin_only_in_the_solver_node(graphs_dir, name):
    twin, twin_type, solver_type = SWAPPED[name]
    a, b = resolved(graphs_dir / name), resolved(graphs_dir / twin)
    sa = next(n for n in a["nodes"] if n["id"] == "solver")
    sb = next(n for n in b["nodes"] if n["id"] == "solver")
    assert sa["type"] == solver_type and sb["type"] == twin_type
    for g in (a, b):
        g["nodes"] = [n if n["id"] != "solver" else None for n in g["nodes"]]
        g.pop("description")      # the prose says which solver
    assert a == b
    prepare(graphs_dir / name)   # and it validates
