"""Numerical stress tests: every case either stays stable or stops at the first bad step with a
NumericalError (exit code 3 from the CLI); no NaN or Inf ever reaches the MCAP file (read back
here, every frame); no particle ever leaves the tank (every frame, and the final state).

Tiny scenes and short times: the shipped graphs at spacing 1 cm (a few hundred particles), or
smaller blocks placed with --set. These assert behaviour, never durations.
"""
import math

import numpy as np
import pytest
import torch

from sphgraph.graph import Node, NodeParams, Port
from sphgraph.graph.loader import load_graph
from sphgraph.nodes.emitters import lattice_mass
from sphgraph.nodes.errors import NumericalError
from sphgraph.nodes.schemas import decode_pointcloud
from sphgraph.nodes.search import radius_pairs
from sphgraph.nodes.solids import BoxSolid
from sphgraph.nodes.types import FLOAT, PARTICLES, Particles
from sphgraph.runtime.cli import main as cli_main
from sphgraph.runtime.mcap_read import read_messages, summary
from sphgraph.runtime.session import default_registry, prepare, run_graph

S = 0.01                      # spacing of every case but the exact-binary ones [m]
WCSPH_DT = 0.4 * S / 20.0     # the acoustic CFL step of the dam break at rest (c = 20 m/s)


class Outcome:
    def __init__(self, prep, result, error, frames, tank, mcap):
        self.prep, self.result, self.error = prep, result, error
        self.frames, self.tank, self.mcap = frames, tank, mcap

    @property
    def stable(self):
        return self.error is None


def run_case(graph, sets, until, out, registry=None, need_frames=True):
    spec = load_graph(graph) if not hasattr(graph, "nodes") else graph
    prep = prepare(spec, sets, registry=registry)
    tank = prep.plan.graph.nodes["tank"].params
    result = error = None
    try:
        result = run_graph(None, prepared=prep, out=out, until=until, progress=False)
    except NumericalError as e:
        error = e
    frames = [(t, decode_pointcloud(m)) for _, t, m in read_messages(out / "run.mcap",
                                                                      "/particles")]
    o = Outcome(prep, result, error, frames, tank, out / "run.mcap")
    check_outcome(o, need_frames)
    return o


def check_outcome(o: Outcome, need_frames=True):
    lo, hi = np.array(o.tank.lo, np.float32), np.array(o.tank.hi, np.float32)
    if need_frames:
        assert o.frames, "the first frame (t = 0) is written"
    for t, f in o.frames:
        for name, arr in f.items():
            assert np.isfinite(arr).all(), f"non-finite {name} in the frame at t = {t}"
        if len(f["x"]):
            x = np.stack([f["x"], f["y"], f["z"]], -1)
            assert (x >= lo).all() and (x <= hi).all(), f"a particle left the tank at t = {t}"
    if o.error is None:
        p = o.result.state["fluid"]
        assert torch.isfinite(p.x).all() and torch.isfinite(p.v).all()
        assert bool(((p.x >= torch.tensor(lo)) & (p.x <= torch.tensor(hi))).all())
    else:
        e = o.error
        assert e.step >= 1 and "numerical blow-up at step" in str(e)
        # nothing at or after the bad step was written, everything before it was kept
        assert all(t < e.time + 1e-12 for t, _ in o.frames)
    # the file is complete (summary and footer), whatever happened
    assert summary(o.mcap)["complete"]
    print(f"\n[stress] {describe(o)}")   # `pytest -s tests/test_stress.py`: docs/benchmarks.md


def describe(o: Outcome) -> str:
    n = len(o.frames[0][1]["x"]) if o.frames else "?"
    if o.error is None:
        p = o.result.state["fluid"]
        vmax = float(p.v.norm(dim=-1).max()) if p.n else 0.0
        return (f"{n} particles: stable, {o.result.steps} steps to t = {o.result.time:.4g} s, "
                f"max speed {vmax:.3g} m/s, {len(o.frames)} frames, all finite, all in the tank")
    return (f"{n} particles: stopped at step {o.error.step} (t = {o.error.time:.4g} s) in "
            f"'{o.error.node_id}': {str(o.error).split(': ', 1)[1][:90]}...; {len(o.frames)} "
            f"good frames kept, all finite, all in the tank")


@pytest.fixture
def out(tmp_path):
    return tmp_path


# -- time steps from 1x to 20x the CFL limit -----------------------------------------------------

@pytest.mark.parametrize("factor", [1, 2, 5, 10, 20])
def test_fixed_step_from_1x_to_20x_the_cfl_limit(graphs_dir, out, factor):
    # frames and front samples every 20 ms, a multiple of every step: no step is cut short
    sets = ["res.low=0.01", f"solver.fixed_dt={factor * WCSPH_DT!r}", "particles.fps=50",
            "front.rate=50"]
    o = run_case(graphs_dir / "dam_break.json", sets, 0.06, out)
    if factor <= 2:
        assert o.stable, f"{factor}x the CFL step must be stable: {o.error}"
        assert o.result.steps == pytest.approx(0.06 / (factor * WCSPH_DT), abs=2)
    if o.error is not None:
        assert o.error.node_id == "integrate"
        assert "max_speed" in str(o.error) or "NaN" in str(o.error)


@pytest.mark.parametrize("factor", [5, 20])
def test_pcisph_at_large_fixed_steps(graphs_dir, out, factor):
    o = run_case(graphs_dir / "dam_break_pcisph.json",
                 ["res.low=0.01", f"solver.fixed_dt={factor * WCSPH_DT!r}", "particles.fps=100"],
                 0.06, out)
    assert o.stable, o.error   # incompressible: 20x the acoustic step is its normal regime


def test_blow_up_exits_3_and_keeps_a_clean_file(graphs_dir, tmp_path, capsys):
    code = cli_main(["run", str(graphs_dir / "dam_break.json"), "--set", "res.low=0.01",
                     "--set", f"solver.fixed_dt={20 * WCSPH_DT!r}", "--until", "0.1",
                     "--out", str(tmp_path), "--quiet"])
    assert code == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "numerical blow-up at step" in err[0]
    assert summary(tmp_path / "run.mcap")["complete"]
    for _, t, m in read_messages(tmp_path / "run.mcap", "/particles"):
        assert all(np.isfinite(a).all() for a in decode_pointcloud(m).values())


# -- a fast drop into the pool -------------------------------------------------------------------

@pytest.mark.parametrize("speed", [10.0, 30.0])
def test_fast_drop_into_the_pool(graphs_dir, out, speed):
    # a drop at 10 and 30 m/s (1.5x the speed of sound) just above a 6 cm pool
    sets = ["res.low=0.0125", f"drop.velocity=[0, {-speed}, 0]", "drop.center=[0.1, 0.1, 0.1]",
            "particles.fps=500"]
    o = run_case(graphs_dir / "splash.json", sets, 0.02, out)
    if o.stable:
        # the impact happened and was absorbed: the drop no longer moves at its entry speed
        assert float(o.result.state["fluid"].v.norm(dim=-1).max()) < speed


# -- very low and very high viscosity ------------------------------------------------------------

def test_zero_viscosity_sloshing(graphs_dir, out):
    o = run_case(graphs_dir / "hydrostatic.json",
                 ["viscosity.nu=0", "column.velocity=[0.5, 0, 0]", "particles.fps=200"], 0.1, out)
    assert o.stable, o.error


def test_high_viscosity_with_its_step_limit_stays_at_rest(graphs_dir, out):
    # nu = 0.1 m^2/s (1e5 x water); the viscosity node hands the solver its viscous limit
    # 0.125 d^2 / nu through the graph's viscosity.dt_limit -> solver.dt_limit edge
    o = run_case(graphs_dir / "hydrostatic.json", ["viscosity.nu=0.1", "particles.fps=200"],
                 0.03, out)
    assert o.stable, o.error
    p = o.result.state["fluid"]
    assert o.result.steps >= 0.03 / (0.125 * S * S / 0.1) - 2   # the viscous limit held the step
    assert float(p.v.norm(dim=-1).mean()) < 0.05               # a viscous column stays still


def without_viscous_limit(graphs_dir):
    spec = load_graph(graphs_dir / "hydrostatic.json")
    edges = [e for e in spec.edges if e.to != "solver.dt_limit"]
    assert len(edges) == len(spec.edges) - 1
    return spec.model_copy(update={"edges": edges})


def test_extreme_viscosity_without_its_step_limit_stops_at_the_first_bad_step(graphs_dir, out):
    # nu = 10 m^2/s with the viscous limit unwired: the explicit step is 200x too long
    o = run_case(without_viscous_limit(graphs_dir), ["viscosity.nu=10", "particles.fps=10000"],
                 0.01, out)
    assert not o.stable
    assert o.error.node_id == "integrate" and "max_speed" in str(o.error)


# -- particles exactly on walls and on cell boundaries -------------------------------------------

def test_particles_exactly_on_the_walls(graphs_dir, out):
    # the lattice starts half a spacing outside: its first and last layers lie on the walls
    h = S / 2
    sets = [f"column.lo=[{-h!r}, {-h!r}, {-h!r}]", f"column.hi=[{0.1 + h!r}, 0.05, {0.1 + h!r}]",
            "particles.fps=200"]
    spec = prepare(graphs_dir / "hydrostatic.json", sets)
    p0 = spec.plan.graph.nodes["column"].run(_ctx(), spacing=S)["particles"]
    on_wall = (p0.x == 0).any(-1) | (p0.x[:, 0] == np.float32(0.1)) | (p0.x[:, 2] == np.float32(0.1))
    assert int(on_wall.sum()) > p0.n // 3           # 281 of 605 touch a wall exactly
    o = run_case(graphs_dir / "hydrostatic.json", sets, 0.05, out)
    assert o.stable, o.error


def test_particles_exactly_on_cell_boundaries(graphs_dir, out):
    # an exact binary spacing (2^-6 m) with the lattice on multiples of it: every coordinate is a
    # multiple of the spacing, half of them multiples of h = 2 spacings (cell faces), and many
    # pairs exactly h apart (excluded: the search is strict, the kernels vanish there)
    s = 2.0 ** -6
    # (one spacing off the walls: the wall case is the test above)
    sets = [f"res.low={s!r}", f"column.lo=[{s / 2!r}, {s / 2!r}, {s / 2!r}]",
            f"column.hi=[{0.0625 + s / 2!r}, {0.0625 + s / 2!r}, {0.0625 + s / 2!r}]",
            "tank.hi=[0.125, 0.1875, 0.125]", "particles.fps=200"]
    prep = prepare(graphs_dir / "hydrostatic.json", sets)
    p0 = prep.plan.graph.nodes["column"].run(_ctx(), spacing=s)["particles"]
    assert torch.equal(torch.remainder(p0.x, s), torch.zeros_like(p0.x))
    assert float(p0.x.min()) == s and p0.n == 64
    on_faces = (torch.remainder(p0.x, p0.support) == 0).any(-1)
    assert int(on_faces.sum()) > p0.n // 2
    i, j = radius_pairs(p0.x, None, p0.support, backend="cell_list")
    bi, bj = radius_pairs(p0.x, None, p0.support, backend="brute")
    assert torch.equal(i, bi) and torch.equal(j, bj)
    d = (p0.x[i] - p0.x[j]).norm(dim=-1)
    assert float(d.max()) < p0.support
    o = run_case(graphs_dir / "hydrostatic.json", sets, 0.05, out)
    assert o.stable, o.error


# -- 0, 1 and 2 particles ------------------------------------------------------------------------

@pytest.mark.parametrize("graph", ["hydrostatic.json", "dam_break.json"])
def test_zero_particles(graphs_dir, out, graph):
    sets = ["column.lo=[0.04, 0.05, 0.01]", "column.hi=[0.045, 0.055, 0.015]"]
    o = run_case(graphs_dir / graph, sets, 0.02, out)
    assert o.stable, o.error
    assert o.result.state["fluid"].n == 0 and o.result.steps > 0
    assert all(len(f["x"]) == 0 for _, f in o.frames)


@pytest.mark.parametrize("count", [1, 2])
def test_one_and_two_particles_fall_and_rest_on_the_floor(graphs_dir, out, count):
    hi_x = 0.05 if count == 1 else 0.06
    sets = ["column.lo=[0.04, 0.05, 0.04]", f"column.hi=[{hi_x}, 0.06, 0.05]", "particles.fps=50"]
    o = run_case(graphs_dir / "hydrostatic.json", sets, 0.3, out)
    assert o.stable, o.error
    p = o.result.state["fluid"]
    assert p.n == count
    # fell 5 cm (t = 0.1 s), landed on the wall samples' cushion and stays there
    assert float(p.x[:, 1].max()) < 0.5 * S + 1e-3
    assert float(p.v.norm(dim=-1).max()) < 0.05


# -- all particles in one cell -------------------------------------------------------------------

def test_a_block_inside_one_neighbour_cell(graphs_dir, out):
    # kernel support 4 spacings: a 3 x 3 x 3 block spans 3 spacings, inside one cell of size h
    sets = ["column.kernel_factor=4", "column.lo=[0.04, 0.04, 0.04]",
            "column.hi=[0.07, 0.07, 0.07]", "particles.fps=200"]
    prep = prepare(graphs_dir / "hydrostatic.json", sets)
    p0 = prep.plan.graph.nodes["column"].run(_ctx(), spacing=S)["particles"]
    assert p0.n == 27
    assert torch.unique(torch.floor(p0.x.double() / (p0.support * 1.001)), dim=0).shape[0] == 1
    o = run_case(graphs_dir / "hydrostatic.json", sets, 0.05, out)
    assert o.stable, o.error


class Preset(Node):
    """Test emitter: the positions in ``Preset.positions`` with the mass of a spacing-S lattice
    (so a cluster denser than the lattice is compressed)."""
    type_name = "test.preset"
    description = "fixed positions (stress tests)"
    inputs = {"spacing": Port(FLOAT, optional=True)}
    outputs = {"particles": Port(PARTICLES)}
    Params = NodeParams
    positions = torch.zeros((0, 3))
    velocities = None

    def run(self, ctx, spacing=None):
        s = float(spacing)
        x = self.positions.to(torch.float32)
        n = x.shape[0]
        v = torch.zeros_like(x) if self.velocities is None else self.velocities.to(x.dtype)
        return {"particles": Particles(x=x, v=v, ids=torch.arange(n),
                                       mass=lattice_mass(s, 2 * s, 1000.0), spacing=s,
                                       support=2 * s, rest_density=1000.0)}


def compressed_cluster_graph(graphs_dir):
    """The hydrostatic tank with its column replaced by 64 particles a quarter spacing apart
    (64x the rest density) inside one cell on the floor."""
    ax = (torch.arange(4, dtype=torch.float64) + 0.5) * 0.25 * S
    g = torch.stack(torch.meshgrid(ax, ax, ax, indexing="ij"), -1).reshape(-1, 3)
    Preset.positions = g + torch.tensor([0.045, 0.0, 0.045], dtype=torch.float64)
    Preset.velocities = None
    reg = default_registry()
    reg.register(Preset)
    spec = load_graph(graphs_dir / "hydrostatic.json")
    spec.node("column").type, spec.node("column").params = "test.preset", {}
    return spec, reg


def test_a_compressed_cluster_in_one_cell_stops_at_the_first_step(graphs_dir, out):
    spec, reg = compressed_cluster_graph(graphs_dir)
    o = run_case(spec, ["particles.fps=1000"], 0.02, out, registry=reg, need_frames=False)
    # the Tait pressure of a 64x compression cannot be integrated: the force limit shrinks the
    # step to ~2e-7 s, and one step still gives thousands of m/s; the run stops there, cleanly
    assert not o.stable
    assert o.error.step == 1 and o.error.node_id == "integrate"
    assert "max_speed" in str(o.error) and "particle" in str(o.error)


def test_a_blow_up_at_the_first_step_keeps_the_initial_frame(graphs_dir, out):
    spec, reg = compressed_cluster_graph(graphs_dir)
    o = run_case(spec, ["particles.fps=1000"], 0.02, out, registry=reg, need_frames=False)
    assert o.error is not None and len(o.frames) == 1


def _ctx():
    from tests.helpers import ctx
    return ctx()


def test_the_cfl_step_admits_no_wall_crossing(graphs_dir, out):
    # the adaptive step with a column thrown at the wall at 20 m/s (the max CFL speed here)
    o = run_case(graphs_dir / "hydrostatic.json",
                 ["column.velocity=[-20, 0, 0]", "column.hi=[0.1, 0.05, 0.1]",
                  "particles.fps=1000"], 0.01, out)
    if o.stable:
        assert math.isfinite(float(o.result.state["fluid"].v.abs().max()))


# -- obstacles -----------------------------------------------------------------------------------

def inside_obstacle(o, frame) -> int:
    q = o.prep.plan.graph.nodes["obstacle"].params
    x = np.stack([frame["x"], frame["y"], frame["z"]], -1)
    lo, hi = np.array(q.lo, np.float32), np.array(q.hi, np.float32)
    return int(((x > lo) & (x < hi)).all(-1).sum())


@pytest.mark.parametrize("speed", [5.0, 40.0])
def test_a_block_thrown_at_the_obstacle_never_enters_it(graphs_dir, out, speed):
    # the SPHERIC Test 2 scene at 5 cm spacing, its water replaced by a small block thrown at the
    # obstacle at 5 and 40 m/s (1 and 8 spacings per 10 ms); fixed steps of 1 ms at 40 m/s are
    # 0.8 spacings, 4 ms at 5 m/s 0.4; every frame (every 2 ms) is checked. The impact throws
    # particles off faster than they came: max_speed is raised so that the run goes on
    dt = 1e-3 if speed > 10 else 4e-3
    sets = ["res.level=low", "res.low=0.05", "column.lo=[0.9, 0.02, 0.35]",
            "column.hi=[1.1, 0.17, 0.65]", f"column.velocity=[{-speed}, 0, 0]",
            "particles.fps=500", "gauges.rate=500", f"solver.fixed_dt={dt!r}",
            "integrate.max_speed=1000"]
    o = run_case(graphs_dir / "dam_break_obstacle.json", sets, 0.06, out)
    assert len(o.frames) > 10
    assert all(inside_obstacle(o, f) == 0 for _, f in o.frames)
    # the block did reach the obstacle: particles touched its front face
    q = o.prep.plan.graph.nodes["obstacle"].params
    solid = BoxSolid(tuple(q.lo), tuple(q.hi))
    closest = min(float(solid.signed_distance(torch.from_numpy(
        np.stack([f["x"], f["y"], f["z"]], -1)).double()).min()) for _, f in o.frames)
    assert closest < 0.01
    if o.stable:
        p = o.result.state["fluid"]
        q = o.prep.plan.graph.nodes["obstacle"].params
        assert not bool(((p.x > torch.tensor(q.lo)) & (p.x < torch.tensor(q.hi))).all(-1).any())


def splash_graph(graphs_dir):
    """SPHERIC Test 2 (graphs/dam_break_obstacle.json at its low level) with its water replaced
    by a splash recorded from that scene at t = 0.88 s (tests/data/dfsph_splash.json): 179
    particles around a pair almost on top of each other in a half-dense sheet."""
    import json
    from pathlib import Path
    data = json.loads((Path(__file__).parent / "data" / "dfsph_splash.json").read_text())
    Preset.positions = torch.tensor(data["x"], dtype=torch.float64)
    Preset.velocities = torch.tensor(data["v"], dtype=torch.float64)
    reg = default_registry()
    reg.register(Preset)
    spec = load_graph(graphs_dir / "dam_break_obstacle.json")
    spec.node("column").type, spec.node("column").params = "test.preset", {}
    return spec, reg, data


SPLASH_SETS = ["res.level=low", "solver.fixed_dt=0.002", "particles.fps=500", "gauges.rate=500"]


def test_dfsph_in_a_splash_at_the_wall_stays_bounded(graphs_dir, out):
    # DFSPH once sent a particle of this splash off at 52 m/s in one step (the run of the whole
    # scene stopped at t = 0.88 s): a neighbour whose gradient sums cancelled took an alpha
    # 800x the prototype's. Its denominator is now floored at 0.1 of it (nodes/dfsph.py)
    spec, reg, data = splash_graph(graphs_dir)
    o = run_case(spec, SPLASH_SETS, 0.02, out, registry=reg)
    assert o.stable, o.error
    assert float(o.result.state["fluid"].v.norm(dim=-1).max()) < 10.0


def test_with_the_former_alpha_floor_the_splash_runs_away(graphs_dir, out, monkeypatch):
    # the same case is the failure it guards against: with alpha's denominator floored at 1e-3
    # of the prototype's (as before), the first step already runs away (past max_speed, or Inf)
    # when nothing else stops it; the guard against a diverging Jacobi iteration (dfsph_jacobi.Best)
    # catches it too, so that is off here until the last run
    import sphgraph.nodes.dfsph as dfsph
    import sphgraph.nodes.dfsph_jacobi as jacobi
    monkeypatch.setattr(dfsph, "ALPHA_FLOOR", 1e-3)
    guard = jacobi.DIVERGING
    monkeypatch.setattr(jacobi, "DIVERGING", None)
    spec, reg, data = splash_graph(graphs_dir)
    o = run_case(spec, SPLASH_SETS, 0.02, out, registry=reg)
    assert not o.stable and o.error.step == 1
    assert "max_speed" in str(o.error) or "NaN or Inf" in str(o.error)
    monkeypatch.setattr(jacobi, "DIVERGING", guard)       # the guard alone holds it
    spec, reg, data = splash_graph(graphs_dir)
    o = run_case(spec, SPLASH_SETS, 0.02, out / "guarded", registry=reg)
    assert o.stable, o.error
