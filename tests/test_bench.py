"""The benchmark commands run and report sane values (never a timing assertion)."""
import json
import math

import pytest

from sphgraph.runtime.bench.common import dam_break_count, fit_exponent, spacing_for_particles
from sphgraph.runtime.cli import main as cli_main


def test_throughput_prints_one_json_line_with_sane_values(capsys):
    code = cli_main(["bench", "throughput", "--particles", "1500", "--steps", "2",
                     "--warmup", "1", "--json"])
    assert code == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 1
    r = json.loads(lines[0])
    for key in ("particles", "steps", "wall_s", "ms_per_step", "particle_steps_per_s", "cpu_s",
                "peak_memory_bytes", "per_node_ms", "machine", "dt", "solver"):
        assert key in r, key
    assert 1000 <= r["particles"] <= 2000
    assert r["steps"] == 2
    assert r["wall_s"] > 0 and math.isfinite(r["wall_s"])
    assert r["ms_per_step"] == pytest.approx(1e3 * r["wall_s"] / 2)
    assert r["particle_steps_per_s"] == pytest.approx(r["particles"] * 2 / r["wall_s"])
    assert r["sim_time"] == pytest.approx(2 * r["dt"], rel=1e-6)   # the fixed step, uncut
    assert r["finite"] is True and r["solver"] == "solver.wcsph"
    assert {"neighbours", "density", "solver", "integrate"} <= set(r["per_node_ms"])
    assert r["peak_memory_bytes"] > 0


def test_bad_options_are_one_line_and_exit_2(capsys):
    assert cli_main(["bench", "throughput", "--particles", "0", "--steps", "2"]) == 2
    assert cli_main(["bench", "throughput", "--solver", "nope", "--steps", "1"]) == 2
    assert cli_main(["bench", "accuracy", "--scenes", "moon"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all(line.startswith("error: ") for line in err)


def test_spacing_for_a_particle_count_and_the_exponent_fit():
    for n in (1500, 7000, 59000, 500_000):
        assert dam_break_count(spacing_for_particles(n)) == pytest.approx(n, rel=0.12)
    assert fit_exponent([1, 2, 4, 8], [3, 6, 12, 24]) == pytest.approx(1.0)
    assert fit_exponent([1], [1]) is None


def test_front_error_against_the_reference_itself_is_zero():
    from sphgraph.runtime.bench.accuracy import front_errors, pareto_front
    from sphgraph.runtime.reference import MARTIN_MOYCE_SQUARE
    a, g = 0.1, 9.81
    series = [(T / math.sqrt(g / a), z * a) for T, z in MARTIN_MOYCE_SQUARE]
    e = front_errors(series, a, g)
    assert e["front_points"] == len(MARTIN_MOYCE_SQUARE)
    assert e["front_rms"] == pytest.approx(0.0, abs=1e-12)
    shifted = front_errors([(t, x + 0.01) for t, x in series], a, g)   # Z + 0.1 everywhere
    assert shifted["front_rms"] == pytest.approx(0.1)
    assert shifted["front_bias"] == pytest.approx(0.1)
    assert pareto_front([(1, 5), (2, 3), (3, 4), (4, 1)]) == [(1, 5), (2, 3), (4, 1)]


def test_a_tiny_accuracy_sweep_writes_json_and_the_plot(tmp_path, capsys):
    code = cli_main(["bench", "accuracy", "--scenes", "hydrostatic", "--solvers", "wcsph",
                     "--hydro-spacings", "0.02", "--cfl", "0.4", "--until", "0.01",
                     "--out", str(tmp_path), "--dispatch", "sequential"])
    assert code == 0
    data = json.loads((tmp_path / "accuracy.json").read_text())
    (row,) = data["runs"]
    assert data["machine"]["dispatch"]["mode"] == "sequential"
    assert row["status"] == "ok" and row["particles"] == 125 and row["steps"] > 0
    for key in ("wall_s", "mean_density_error", "max_density_error", "energy_drift",
                "pressure_error"):
        assert math.isfinite(row[key]), key
    assert (tmp_path / "accuracy_pareto.png").stat().st_size > 1000


def test_a_tiny_validation_run_writes_json_and_the_figures(tmp_path, capsys):
    code = cli_main(["bench", "validation", "--parts", "spheric,hydrostatic,front",
                     "--levels", "low", "--until", "0.04", "--set", "res.low=0.1",
                     "--solvers", "wcsph,pcisph", "--hydro-levels", "low",
                     "--hydro-set", "res.low=0.0125", "--hydro-until", "0.32",
                     "--front-levels", "low", "--front-set", "res.low=0.025",
                     "--out", str(tmp_path)])
    assert code == 0
    data = json.loads((tmp_path / "validation.json").read_text())
    (sph,) = data["spheric"]
    assert sph["status"] == "ok" and sph["level"] == "low" and sph["spacing"] == 0.1
    assert sph["gauges"]["time"] == pytest.approx([0.0, 0.02, 0.04])
    # at t = 0 the reservoir gauge reads the column, filled exactly to its 0.55 m (6 layers
    # stretched from 0.1 to 0.0917 m), the others dry; the experiment's H4 starts at 0.547 m
    assert sph["gauges"]["H4"][0] == pytest.approx(0.55, abs=0.01)
    assert sph["gauges"]["H1"][0] == 0.0
    assert all(math.isfinite(sph["rms"][g]) for g in ("H1", "H2", "H3", "H4"))
    assert (tmp_path / "spheric_low" / "run.mcap").is_file()
    hydro = data["hydrostatic"]
    assert [r["solver"] for r in hydro] == ["wcsph", "pcisph"]
    assert all(r["status"] == "ok" and math.isfinite(r["pressure_error"]) for r in hydro)
    (front,) = data["front"]
    assert front["status"] == "ok" and front["rms_probe"] is not None
    assert front["rms_frames"] is not None
    for png in ("spheric_gauges.png", "hydrostatic_pressure.png", "front.png"):
        assert (tmp_path / png).stat().st_size > 10_000


def test_validation_rejects_bad_options(capsys):
    assert cli_main(["bench", "validation", "--parts", "nonsense"]) == 2
    assert "--parts: unknown part" in capsys.readouterr().err
    assert cli_main(["bench", "validation", "--hydro-levels", "huge"]) == 2


def _bench_script(name: str):
    """bench/NAME.py, a script, imported as a module."""
    import importlib.util
    from pathlib import Path
    path = Path(__file__).resolve().parents[1] / "bench" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(f"bench_{name}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("walls, met", [
    ({"hr": [5.0, 5.4, 5.2], "hr_guided": [5.3, 5.9, 5.6]}, True),     # fastest +6 %
    ({"hr": [5.0, 5.4, 5.2], "hr_guided": [5.6, 5.7, 5.8]}, False),    # fastest +12 %
])
def test_the_obstacle_bar_reads_the_fastest_runs_and_shows_the_spread(walls, met):
    """The cost half of the obstacle's bar is the fastest guided run against the fastest
    uncontrolled one; the line also gives the medians' overhead and the pairs' range, worked
    out here by hand."""
    bench = _bench_script("control")
    times = {k: [{"wall_s": w, "cpu_s": 2 * w} for w in v] for k, v in walls.items()}
    fastest = min(walls["hr_guided"]) / min(walls["hr"]) - 1
    pairs = [g / h - 1 for h, g in zip(walls["hr"], walls["hr_guided"])]
    median = sorted(walls["hr_guided"])[1] / sorted(walls["hr"])[1] - 1
    timing = {"runs": times, **bench.overheads(times)}
    assert timing["wall_overhead"] == pytest.approx(fastest)
    assert timing["cpu_overhead"] == pytest.approx(fastest)
    assert timing["median_wall_overhead"] == pytest.approx(median)
    assert timing["pair_wall_overheads"] == pytest.approx(pairs)
    report = {"runs": {"hr": {}, "hr_guided": {"closer_than_uncontrolled": 2.3}}}
    [line] = bench.bars("dam_break_obstacle", report, timing)
    assert line.startswith("bar (guided >= 2x closer, <= 10 % wall, interleaved): "
                           + ("met" if met else "NOT met"))
    assert f"{100 * fastest:+.1f} % wall" in line
    assert f"medians {100 * median:+.1f} %" in line
    assert f"pair by pair {100 * min(pairs):+.1f} to {100 * max(pairs):+.1f} %" in line


def test_pooled_rounds_give_the_median_pair_and_an_interval_around_it(tmp_path):
    """--pool: every round's pairs in one median (worked out by hand here), a bootstrap
    interval that holds it and repeats run to run (a fixed seed), the rounds that met the
    bar's own measure counted; a round without interleaved timing is a clear error."""
    bench = _bench_script("control")
    rounds = [{"hr": [5.0, 5.2], "hr_guided": [5.3, 5.9]},       # fastest +6 %: met
              {"hr": [4.0, 4.4], "hr_guided": [4.5, 4.6]}]       # fastest +12.5 %: not met
    paths = []
    for n, walls in enumerate(rounds):
        times = {k: [{"wall_s": w, "cpu_s": w} for w in v] for k, v in walls.items()}
        path = tmp_path / f"round{n}.json"
        path.write_text(json.dumps({"interleaved": {"runs": times, **bench.overheads(times)}}))
        paths.append(str(path))
    pairs = sorted([5.3 / 5.0 - 1, 5.9 / 5.2 - 1, 4.5 / 4.0 - 1, 4.6 / 4.4 - 1])
    p = bench.pooled(paths, resamples=2000)
    assert p["pairs"] == 4 and p["rounds"] == 2 and p["rounds_met"] == 1
    assert p["median_pair_overhead"] == pytest.approx((pairs[1] + pairs[2]) / 2)
    low, high = p["interval_95"]
    assert pairs[0] <= low <= p["median_pair_overhead"] <= high <= pairs[-1]
    assert bench.pooled(paths, resamples=2000) == p
    bare = tmp_path / "bare.json"
    bare.write_text(json.dumps({"runs": {}}))
    with pytest.raises(SystemExit, match="bare.json: no interleaved timing"):
        bench.pooled([str(bare)])


def test_the_independent_check_deposits_cubes_by_their_exact_overlaps():
    """A lattice of cubes tiling a box gives each cell of the check's own grid the box's
    overlap with it over the box's volume (worked out by hand, per axis); cubes beyond the
    tank are moved inside it first; the smoothing keeps the volume away from the grid's
    edges and sigma 0 leaves the field as it is."""
    import numpy as np
    check = _bench_script("distance_check")
    side, n = 0.1, 4                                          # a 0.4 m box of 64 cubes
    centres = (np.arange(n) + 0.5) * side
    x = np.stack(np.meshgrid(centres, centres, centres, indexing="ij"), -1).reshape(-1, 3)
    cell, lo, shape = 0.07, np.array([-0.05, -0.05, -0.05]), (8, 8, 8)
    g = check.cube_occupancy(x + 0.1, side, lo, cell, shape, None)
    edges = lo[0] + cell * np.arange(9)
    per_axis = np.clip(np.minimum(edges[1:], 0.5) - np.maximum(edges[:-1], 0.1), 0, None) / 0.4
    want = per_axis[:, None, None] * per_axis[None, :, None] * per_axis[None, None, :]
    assert np.allclose(g, want, atol=1e-12) and abs(g.sum() - 1.0) < 1e-12
    tank = (np.zeros(3), np.full(3, 0.4))
    beyond = np.array([[-1.0, 0.2, 0.2], [0.2, 0.2, 7.0]])          # beyond two walls
    inside = np.array([[0.05, 0.2, 0.2], [0.2, 0.2, 0.35]])          # against them
    assert np.allclose(check.cube_occupancy(beyond, side, lo, cell, shape, tank),
                       check.cube_occupancy(inside, side, lo, cell, shape, None))
    blob = np.zeros((30, 30, 30))
    blob[12:18, 12:18, 12:18] = 1.0
    smooth = check.gaussian(blob, 1.5)
    assert abs(smooth.sum() - blob.sum()) < 1e-9 and smooth.max() < 1.0
    assert check.gaussian(blob, 0) is blob


def test_the_state_ops_bench_compares_arms_that_agree_and_restores_the_kernels(capsys):
    """bench/state_ops.py: its "before" arm runs the compositions and makes the per-step
    tensors anew, its "after" arm the kernels and caches; both give the same state bit for
    bit (what its docstring promises), and the run leaves the library as it found it."""
    import torch

    from sphgraph.nodes import dfsph, forces, solids, state_ops
    from sphgraph.runtime.session import run_graph
    bench = _bench_script("state_ops")
    graph = bench.GRAPHS / "splash_preview.json"
    states = {}
    for name, arm in (("before", bench.BEFORE), ("after", bench.AFTER)):
        bench.use(arm)
        assert (state_ops._native((torch.zeros(4, 3),)) is None) == (name == "before")
        p = run_graph(graph, until=0.02, progress=False).state["fluid"]
        states[name] = (p.x.view(torch.int32).clone(), p.v.view(torch.int32).clone())
    assert all(torch.equal(a, b) for a, b in zip(states["before"], states["after"]))
    assert bench.main(["--rounds", "1", "--until", "0.01"]) == 0
    out = capsys.readouterr().out
    assert "after / before, median pair" in out and "splash_preview to 0.01 s" in out
    assert (state_ops._native, solids._box_tensors, forces._constant_vector,
            dfsph.PairGradients.gain) == tuple(bench.AFTER.values())
