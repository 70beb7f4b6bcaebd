"""Guided matching (docs/control.md "Guided matching"): the guide grid against
exact volumes, the position term against the analytic velocity of a rigid displacement, the
divergence the correction causes, a displaced blob pulled back with the analytic decay, gain
zero bit for bit, guides of another scene rejected, and every solver stable."""
import json
import math
from dataclasses import replace

import pytest
import torch

from sphgraph.graph.loader import graph_from_dict
from sphgraph.nodes.control.guide_grid import GuideGrid, decode, encode
from sphgraph.nodes.control.guide_region import region_weights
from sphgraph.nodes.control.guide_block import Block
from sphgraph.nodes.control.guide_solve import guide_correction
from sphgraph.nodes.dfsph import density_rate
from sphgraph.runtime.cli import main
from sphgraph.runtime.compare import read_frames
from sphgraph.runtime.demo import record_margin
from sphgraph.runtime.mcap_read import recover_messages
from sphgraph.runtime.session import run_graph
from tests.conftest import ROOT
from tests.helpers import fluid_box, neighbours, resolved

GRAPHS = ROOT / "graphs"
BOX = ((0.0, 0.0, 0.0), (0.2, 0.2, 0.2))


def grid20(sigma=0.01, walls=BOX):
    return GuideGrid((0.0, 0.0, 0.0), 0.01, (20, 20, 20), sigma, walls)


def box(lo, hi, s, shift=(0.0, 0.0, 0.0)):
    p = fluid_box(lo, hi, s)
    return p.x + torch.tensor(shift), p.v


# -- the grid -------------------------------------------------------------------------------

@pytest.mark.parametrize("spacing", [0.01, 0.005, 0.004])
def test_a_lattice_box_gives_the_same_occupancy_at_every_spacing(spacing):
    """Cubes deposited by exact overlap: the box's indicator, whatever the spacing (and
    whether or not the lattice lines up with the cells), smoothed the same way."""
    g = grid20()
    lo, hi = (0.053, 0.05, 0.047), (0.153, 0.15, 0.147)
    ref = g.fields(*box(lo, hi, 0.01), 0.01)[0]
    x, v = box(lo, hi, spacing)
    raw = g.deposit(x, v, spacing)
    assert float(raw[0].sum()) * 0.01 ** 3 == pytest.approx(x.shape[0] * spacing ** 3, rel=1e-5)
    assert float(raw[0].max()) == pytest.approx(1.0, abs=1e-5)   # full cells: volume fraction 1
    assert float((g.smooth(raw)[0] - ref).abs().max()) < 1e-5


def test_cubes_are_kept_inside_the_walls():
    g = grid20()
    x = torch.tensor([[-0.004, 0.1, 0.1], [0.1, 0.1, 0.1]])
    f = g.deposit(x, torch.zeros_like(x), 0.01)
    assert float(f[0, 0].sum()) == pytest.approx(1.0, abs=1e-6)     # [0, 0.01]: the first cell
    assert float(f[0].sum()) == pytest.approx(2.0, abs=1e-6)


def test_momentum_and_sampling_round_trip():
    g = grid20()
    x, _ = box((0.05, 0.05, 0.05), (0.15, 0.15, 0.15), 0.005)
    v0 = torch.tensor([0.3, -0.2, 0.1])
    f = g.fields(x, v0.expand_as(x), 0.005)
    inner = x[((x - 0.1).abs() < 0.02).all(-1)]
    u = g.sample(f[1:] / f[0].clamp_min(1e-6), inner)
    assert torch.allclose(u, v0.expand_as(u), atol=1e-5)
    assert torch.allclose(decode(encode(f[0]), g.cells).reshape(g.shape), f[0], atol=1e-3)


def test_region_weights_are_the_points_weights_inside_their_spheres_only():
    g = grid20()
    pts = torch.tensor([[0.05, 0.05, 0.05], [0.15, 0.15, 0.15]])
    w, s = region_weights(g, pts, torch.tensor([0.04, 0.04]), torch.tensor([0.5, 0.0]))
    c = g.centres("cpu").reshape(20, 20, 20, 3)
    d0 = (c - pts[0]).norm(dim=-1)
    assert float(w[d0 < 0.03].min()) == pytest.approx(0.5) and float(w[d0 > 0.04].max()) == 0.0
    assert float(s[d0 < 0.03].min()) == 1.0
    assert float(s[(c - pts[1]).norm(dim=-1) < 0.04].max()) == 0.0   # weight 0: no control


# -- the correction -------------------------------------------------------------------------

def displaced(d, tau_x=0.1, reach=2.0, cell=0.01, coarsening=1):
    n = round(0.2 / cell)
    g = GuideGrid((0.0, 0.0, 0.0), cell, (n, n, n), 0.01, BOX)
    lr = g.fields(*box((0.05, 0.05, 0.05), (0.15, 0.15, 0.15), 0.01), 0.01)
    x, v = box((0.05, 0.05, 0.05), (0.15, 0.15, 0.15), 0.005, (d, 0.0, 0.0))
    hr = g.fields_block(x, v, 0.005)
    c = guide_correction(g, Block(lr), hr, torch.ones(2, n, n, n), 1.0, 1.0 / tau_x, reach,
                         10.0, 1e-3, 500, coarsening)
    return g, c, x, v


@pytest.mark.parametrize("d, cell, coarsening", [(0.002, 0.01, 1), (0.005, 0.01, 1),
                                                 (0.015, 0.01, 1), (0.005, 0.005, 2),
                                                 (0.015, 0.005, 2), (0.005, 0.004, 3)])
def test_a_rigidly_displaced_body_gets_the_velocity_that_carries_it_back(d, cell, coarsening):
    """Linearised transport: HR displaced by d has e = -d . grad phi, solved by g = -d / tau;
    the same when the solve runs on the guide grid coarsened by a whole factor (the fields and
    the gradient on the fine grid; 0.2 m / 0.004 m = 50 cells, coarsened by 3: a partial last
    coarse cell)."""
    g, c, x, _ = displaced(d, cell=cell, coarsening=coarsening)
    u = g.sample(c.dv.values, x, c.dv.start)[:, :3]
    assert float(u[:, 0].mean()) == pytest.approx(-d / 0.1, rel=0.05)
    assert float(u[:, 1:].abs().mean()) < 0.01 * d / 0.1
    assert float(u[:, 0].std()) < 0.15 * d / 0.1                    # as a whole, not stretched


def test_the_correction_causes_little_density_rate_inside_the_fluid():
    """The SPH continuity equation applied to the correction alone: more than two smoothing
    lengths inside the fluid its density rate is a small fraction of what a divergent (radial)
    field of the same largest speed causes, on average and at its worst."""
    g, c, x, v = displaced(0.005)
    p = replace(fluid_box((0.05, 0.05, 0.05), (0.15, 0.15, 0.15), 0.005), x=x)
    nb = neighbours(p)
    dv = g.sample(c.dv.values, x, c.dv.start)[:, :3]
    rate = density_rate(p, nb, None, dv) / p.rest_density             # (1/rho0) Drho/Dt [1/s]
    speed = float(dv.norm(dim=-1).max())
    radial = (x - x.mean(0)) / float((x - x.mean(0)).norm(dim=-1).max()) * speed
    ref = density_rate(p, nb, None, radial) / p.rest_density
    interior = ((x - x.mean(0)).abs() < 0.03).all(-1)
    scale = float(ref[interior].abs().mean())
    assert float(rate[interior].abs().mean()) < 0.05 * scale
    assert float(rate[interior].abs().max()) < 0.2 * scale


# -- runs -----------------------------------------------------------------------------------

def blob_graph(kind, lo, hi, keyframes=None, solver="solver.dfsph", record=None, **guide):
    """A cube of fluid at rest in zero gravity in a closed tank; ``kind`` preview (records
    keyframes and the guide) or guided."""
    g = resolved(GRAPHS / f"splash_{'preview' if kind == 'preview' else 'guided'}.json")
    drop = {"drop", "fluid"}
    g["nodes"] = [n for n in g["nodes"] if n["id"] not in drop]
    g["edges"] = [e for e in g["edges"] if e["from"].split(".")[0] not in drop
                  and e["to"].split(".")[0] not in drop]
    g["edges"].append({"from": "pool.particles", "to": "tank.particles"})
    g["state"]["fluid"]["init"] = "pool.particles"
    for n in g["nodes"]:
        if n["id"] == "pool":
            n["params"].update(lo=list(lo), hi=list(hi))
        if n["id"] == "gravity":
            n["params"]["g"] = [0.0, 0.0, 0.0]
        if n["id"] == "solver":
            n["type"], n["params"] = solver, ({"sound_speed": 20.0} if solver == "solver.wcsph"
                                              else {"max_dt": 0.002})
        if n["id"] == "place":
            n["params"] = {"strategy": "points",
                           "points": [{"x": [0.1, 0.1, 0.1], "radius": 0.09, "weight": 1.0}]}
        if n["id"] == "record":
            n["params"] = {"rate": 200, **(record or {})}
        if n["id"] == "particles":
            n["params"]["fps"] = 200
        if n["id"] == "match":
            n["params"] = {"keyframes": str(keyframes), **guide}
    return graph_from_dict(g, f"blob_{kind}")


def centroid_series(path):
    return [(f.time, f.x.astype("float64").mean(0)) for f in read_frames(path)]


def run_blob_preview(out, **record):
    run_graph(blob_graph("preview", (0.06, 0.06, 0.06), (0.14, 0.14, 0.14), record=record),
              out=out, until=0.25, progress=False)
    return out / "run.mcap"


@pytest.fixture(scope="module")
def blob_preview(tmp_path_factory):
    return run_blob_preview(tmp_path_factory.mktemp("blob") / "lr")


@pytest.mark.parametrize("tau_v", [0.0, 0.01])
def test_a_displaced_blob_is_pulled_back_with_the_analytic_decay(tmp_path, blob_preview, tau_v):
    """The preview's cube rests at x = 0.06..0.14, the HR cube 1.5 preview spacings further.
    With the velocity term at tau_v the centroid offset follows the discrete model of the
    updates: s <- s + beta (g - s), g = -e (1 - exp(-dt/tau_x)) / dt, e <- e + dt s (beta = 1
    - exp(-dt / tau_v), 1 for tau_v = 0: then e(t) = e0 exp(-(t - dt) / tau_x) exactly) and
    the blob comes to rest there: no momentum is left and its density stays at rest density."""
    pulled_back(tmp_path, blob_preview, tau_v)


def test_a_displaced_blob_on_half_spacing_guide_cells_is_pulled_back(tmp_path):
    """The same with the preview's guide on cells of half its spacing: the position term's
    solve then runs on cells of the spacing (solve_cell's default, coarsened by 2)."""
    preview = run_blob_preview(tmp_path / "lr", guide_cell=0.005)
    pulled_back(tmp_path, preview, 0.01)


def pulled_back(tmp_path, preview, tau_v):
    d, tau_x, dt = 0.015, 0.04, 0.005
    g = blob_graph("guided", (0.075, 0.06, 0.06), (0.155, 0.14, 0.14), preview,
                   position_time=tau_x, velocity_time=tau_v, ramp=0.0, interval=dt)
    out = tmp_path / "hr"
    res = run_graph(g, sets=["res.level=medium"], out=out, until=0.25, progress=False)
    series = centroid_series(out / "run.mcap")
    x0 = series[0][1][0] - d
    beta = 1.0 if tau_v == 0 else 1.0 - math.exp(-dt / tau_v)
    gain = (1.0 - math.exp(-dt / tau_x)) / dt
    model, e, s, t = {0.0: d, dt: d}, d, 0.0, dt     # the first update is at t = dt
    while t < 0.25:
        s += beta * (-gain * e - s)
        e += dt * s
        t = round(t + dt, 9)
        model[t] = e
    checked = 0
    for time, c in series:
        tk = round(math.floor(time / dt + 1e-6) * dt, 9)
        # between updates the blob moves at the velocity the last one gave it
        a, b = model[tk], model.get(round(tk + dt, 9), model[tk])
        want = a + (b - a) * (time - tk) / dt
        assert c[0] - x0 == pytest.approx(want, abs=0.06 * d), time
        checked += 1
    assert checked > 40 and abs(series[-1][1][0] - x0) < 0.02 * d
    p = res.state["fluid"]
    momentum = float((p.mass * p.v.double().sum(0)).norm())
    assert momentum < 0.02 * p.mass * p.n * d / tau_x
    nb = neighbours(p)
    from sphgraph.nodes.density import summation_density
    rho = summation_density(p, nb, None)
    interior = ((p.x - p.x.mean(0)).abs() < 0.02).all(-1)
    assert float((rho[interior] / p.rest_density - 1).abs().max()) < 0.01


def splash_preview(tmp_path, until, **record):
    g = resolved(GRAPHS / "splash_preview.json")
    for n in g["nodes"]:
        if n["id"] == "record":
            n["params"].update(record)
    out = tmp_path / "lr"
    graph = graph_from_dict(g, "preview")
    # one recorder interval longer than the HR runs (as the demo runs it): keyframes and guide
    # frames then cover their end
    run_graph(graph, out=out, until=until + record_margin(graph), progress=False)
    return out / "run.mcap"


def test_gain_zero_gives_the_uncontrolled_run_bit_for_bit(tmp_path):
    path = splash_preview(tmp_path, 0.03)
    sets = ["res.level=low"]
    ref = run_graph(GRAPHS / "splash.json", sets=sets, until=0.03, progress=False)
    off = run_graph(GRAPHS / "splash_guided.json", sets=sets + [f"match.keyframes={path}",
                                                                "match.gain=0"],
                    until=0.03, progress=False)
    on = run_graph(GRAPHS / "splash_guided.json", sets=sets + [f"match.keyframes={path}"],
                   until=0.03, progress=False)
    a, b, c = (r.state["fluid"] for r in (ref, off, on))
    assert off.steps == ref.steps and torch.equal(a.x, b.x) and torch.equal(a.v, b.v)
    assert not torch.equal(a.v, c.v)                     # with a gain, control does act


def test_the_guided_run_does_not_depend_on_the_thread_count(tmp_path):
    """The guide's grid work runs on one thread (guide_grid.one_thread): the guided splash gives
    the same particles bit for bit at 1 and 2 torch threads (its sums were split by thread
    before), and the thread count is restored after each update."""
    path = splash_preview(tmp_path, 0.03)
    sets = ["res.level=low", f"match.keyframes={path}"]
    before = torch.get_num_threads()
    states = []
    try:
        for threads in (1, 2):
            torch.set_num_threads(threads)
            r = run_graph(GRAPHS / "splash_guided.json", sets=sets, until=0.03, progress=False)
            assert torch.get_num_threads() == threads
            states.append(r.state["fluid"])
    finally:
        torch.set_num_threads(before)
    a, b = states
    assert torch.equal(a.x, b.x) and torch.equal(a.v, b.v)


def test_guide_of_another_scene_is_rejected(tmp_path, capsys):
    path = splash_preview(tmp_path, 0.03)
    g = resolved(GRAPHS / "splash_guided.json")
    for n in g["nodes"]:
        if n["id"] == "pool":
            n["params"]["hi"] = [0.2, 0.12, 0.2]          # a deeper pool: another scene
        if n["id"] == "match":
            n["params"]["keyframes"] = str(path)
    gf = tmp_path / "other.json"
    gf.write_text(json.dumps(g))
    assert main(["run", str(gf), "--until", "0.02", "--quiet", "--set", "res.level=low"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "node 'match' param 'keyframes'" in err[0]
    assert "another scene" in err[0]
    bare = splash_preview(tmp_path / "bare", 0.03, guide=False)
    assert main(["run", str(GRAPHS / "splash_guided.json"), "--until", "0.02", "--quiet",
                 "--set", f"match.keyframes={bare}"]) == 2
    err = capsys.readouterr().err
    assert "/guide" in err and "guide: true" in err


@pytest.fixture(scope="module")
def impact_preview(tmp_path_factory):
    return splash_preview(tmp_path_factory.mktemp("impact"), 0.12)


@pytest.mark.parametrize("solver", ["solver.wcsph", "solver.pcisph", "solver.dfsph"])
def test_every_solver_runs_the_guided_graph_stably(tmp_path, impact_preview, solver):
    """The splash's impact (the drop lands at 0.075 s), guided at a strong gain: finite, no
    runaway speed, every position solve converged, the density error bounded."""
    path = impact_preview
    g = resolved(GRAPHS / "splash_guided.json")
    for n in g["nodes"]:
        if n["id"] == "solver":
            n["type"], n["params"] = solver, ({"sound_speed": 20.0} if solver == "solver.wcsph"
                                              else {})
        if n["id"] == "match":
            n["params"].update(keyframes=str(path), position_time=0.03, velocity_time=0.01)
    out = tmp_path / solver
    res = run_graph(graph_from_dict(g, solver), sets=["res.level=low"], out=out, until=0.12,
                    progress=False)
    p = res.state["fluid"]
    assert bool(torch.isfinite(p.x).all()) and float(p.v.norm(dim=-1).max()) < 3.0
    logged = [m for _, _, m in recover_messages(out / "run.mcap", "/control/residuals")]
    assert len(logged) >= 20 and all(m["converged"] for m in logged)
    assert max(m["max_dv"] for m in logged) < 0.5
    from sphgraph.nodes.density import summation_density
    from tests.helpers import tank
    b = tank(p, (0.0, 0.0, 0.0), (0.2, 0.3, 0.2))
    rho = summation_density(p, neighbours(p, b), b)
    assert float((rho / p.rest_density - 1).max()) < 0.05


def test_guided_graphs_add_only_the_guide_to_their_blended_twin():
    for scene in ("splash", "dam_break", "collision", "dam_break_obstacle"):
        a = resolved(GRAPHS / f"{scene}_blended.json")
        b = resolved(GRAPHS / f"{scene}_guided.json")
        na = {n["id"]: n for n in a["nodes"]}
        nb = {n["id"]: n for n in b["nodes"]}
        assert set(na) == set(nb) and nb["match"]["type"] == "control.guide"
        assert all(na[k] == nb[k] for k in na if k != "match")
        assert b["state"] == a["state"]
        dt = {"from": "solver.dt", "to": "match.dt"}      # blended has it when it relaxes
        assert sorted(map(json.dumps, b["edges"])) == sorted(
            map(json.dumps, a["edges"] + ([] if dt in a["edges"] else [dt])))


def test_a_coarsening_larger_than_a_side_of_the_grid_is_capped():
    """A solve coarsened by more cells than the grid has along an axis runs at the grid's
    smallest side (here 2), and still solves: the flux of a uniform source through a closed
    box is all screening, psi = -L^2 rhs (uniform a)."""
    from sphgraph.nodes.control.guide_solve import coarsened_screened_poisson
    a, rhs = torch.ones(2, 5, 4), torch.full((2, 5, 4), 3.0)
    sol = coarsened_screened_poisson(a, rhs, 0.01, 3, 0.1, 1e-6, 200)
    assert sol.converged and sol.psi.shape == (2, 5, 4)
    assert torch.allclose(sol.psi, torch.full_like(rhs, -3.0 * 0.1 ** 2), rtol=1e-4)
