"""``sphgraph demo``: --set reaches exactly the graphs that can take it, the preview covers the
HR runs, --list names every scene, and the detail figures against analytic cases."""
import json

import numpy as np
import pytest

from sphgraph.runtime.cli import main
from sphgraph.runtime.demo import GRAPHS, RUNS, SCENES, run_demo, scene_list, selected_runs, \
    user_sets
from sphgraph.runtime.detail import SPRAY_NEIGHBOURS, frame_figures
from sphgraph.runtime.errors import CommandError
from sphgraph.runtime.replay import open_log


def splash_graphs():
    return [GRAPHS / f"splash{s}.json" for s in ("_preview", "", "_controlled", "_blended",
                                                  "_guided")]


def test_set_goes_to_the_graphs_whose_node_has_the_parameter():
    sets = user_sets(splash_graphs(), ["viscosity.nu=6e-4", "match.position_time=0.05",
                                       "match.tolerance=1e-5", "record.guide_rate=200",
                                       "run.seed=3"])
    preview, plain, standard, blended, guided = sets
    assert preview == ["viscosity.nu=6e-4", "record.guide_rate=200", "run.seed=3"]
    assert plain == ["viscosity.nu=6e-4", "run.seed=3"]
    assert standard == blended == ["viscosity.nu=6e-4", "match.tolerance=1e-5", "run.seed=3"]
    assert guided == ["viscosity.nu=6e-4", "match.position_time=0.05", "run.seed=3"]


@pytest.mark.parametrize("bad, says", [
    ("viscosty.nu=1", "no node 'viscosty' in any graph of the demo (did you mean 'viscosity'?)"),
    ("match.bogus=1", "no node 'match' in any graph of the demo has a parameter 'bogus'"),
    ("res.level=high", "the demo sets res.level itself"),
    ("match.keyframes=x.mcap", "the demo sets match.keyframes itself"),
])
def test_a_set_no_graph_can_take_is_a_clear_error(bad, says, capsys):
    with pytest.raises(CommandError) as e:
        user_sets(splash_graphs(), [bad])
    assert says in str(e.value)
    assert main(["demo", "splash", "--out", "unused", "--set", bad]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and says in err


def test_demo_applies_sets_to_every_run_that_has_the_node(tmp_path):
    out = tmp_path / "demo"
    report = run_demo("splash", out, lr="low", hr="low", until=0.02, progress=False,
                      log=lambda *a: None, sets=["viscosity.nu=6e-4", "match.position_time=0.05"])
    assert set(report["runs"]) == {"hr", "hr_standard", "hr_blended", "hr_guided"}
    assert report["sets"] == ["viscosity.nu=6e-4", "match.position_time=0.05"]
    for d in ("lr", "hr", "hr_standard", "hr_blended", "hr_guided"):
        graph = open_log(out / d / "run.mcap").graph
        nodes = {n["id"]: n for n in graph["nodes"]}
        assert nodes["viscosity"]["params"]["nu"] == 6e-4
        if "match" in nodes:
            assert ("position_time" in nodes["match"]["params"]) == (d == "hr_guided")
    # the preview runs one recorder interval longer (the longer of its keyframes', 60 a
    # second, and its guide frames', 100), so both cover the HR runs' end
    lr_end = float(open_log(out / "lr" / "run.mcap").metadata["sphgraph"]["end_time"])
    assert lr_end == pytest.approx(0.02 + 1 / 60)
    saved = json.loads((out / "compare.json").read_text())
    assert saved["runs"]["hr_guided"]["detail"]["kinetic_energy"] > 0
    assert (out / "side_by_side.png").stat().st_size > 0


def test_lr_set_reaches_the_preview_alone_and_hr_set_the_hr_runs_alone(tmp_path):
    out = tmp_path / "demo"
    report = run_demo("splash", out, lr="low", hr="low", until=0.02, progress=False,
                      log=lambda *a: None, only=["guided"],
                      sets=["solver.cfl=0.3", "solver.max_dt=0.004"],
                      lr_sets=["solver.cfl=0.8"],
                      hr_sets=["solver.max_dt=0.003", "match.position_time=0.05"])
    assert (report["sets"], report["lr_sets"], report["hr_sets"]) == \
        (["solver.cfl=0.3", "solver.max_dt=0.004"], ["solver.cfl=0.8"],
         ["solver.max_dt=0.003", "match.position_time=0.05"])
    solver = {}
    for d in ("lr", "hr", "hr_guided"):
        nodes = {n["id"]: n for n in open_log(out / d / "run.mcap").graph["nodes"]}
        solver[d] = (nodes["solver"]["params"]["cfl"], nodes["solver"]["params"]["max_dt"])
        if d == "hr_guided":
            assert nodes["match"]["params"]["position_time"] == 0.05
    # each side's flags after --set, on that side alone
    assert solver == {"lr": (0.8, 0.004), "hr": (0.3, 0.003), "hr_guided": (0.3, 0.003)}


@pytest.mark.parametrize("flag, bad, says", [
    ("--lr-set", "match.position_time=1", "--lr-set 'match.position_time=1': no node 'match' "
     "in the preview's graph"),
    ("--hr-set", "record.rate=10", "--hr-set 'record.rate=10': no node 'record' in any HR "
     "graph"),
    ("--lr-set", "res.level=high", "the demo sets res.level itself"),
    ("--lr-set", "record.bogus=1", "--lr-set 'record.bogus=1': no node 'record' in the "
     "preview's graph has a parameter 'bogus'"),
    ("--hr-set", "run.end_time=0.1", "--hr-set 'run.end_time=0.1': every run of the demo "
     "covers the same window (use --until)"),
    ("--lr-set", "run.end_time=0.1", "covers the same window (use --until)"),
])
def test_a_per_side_set_its_side_cannot_take_is_a_clear_error(flag, bad, says, capsys):
    assert main(["demo", "splash", "--out", "unused", flag, bad]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and says in err


def test_only_keeps_the_named_controlled_runs_and_the_uncontrolled_one(capsys):
    assert selected_runs(None) == RUNS
    assert [d for d, _, _ in selected_runs(["guided"])] == ["hr", "hr_guided"]
    assert [d for d, _, _ in selected_runs(["blended", "standard"])] == \
        ["hr", "hr_standard", "hr_blended"]
    with pytest.raises(CommandError, match="--only guide: expected some of standard, "
                       "blended, guided"):
        selected_runs(["guide"])
    assert main(["demo", "splash", "--out", "unused", "--only", "guided,oracle"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--only oracle" in err


def test_list_names_every_scene_ready():
    text = scene_list()
    for scene in SCENES:
        line = next(row for row in text.splitlines() if row.startswith(scene + " "))
        assert "ready" in line and f"{scene}_guided.json" in line


def lattice(n, d, origin=0.0):
    a = origin + d * np.arange(n)
    return np.stack(np.meshgrid(a, a, a, indexing="ij"), -1).reshape(-1, 3)


def test_detail_figures_of_analytic_flows():
    """A uniform flow has no motion finer than the preview's scale; a velocity alternating from
    particle to particle is all fine motion; a particle far from the rest is spray."""
    x = lattice(10, 0.005, 0.05)
    s, h = 0.005, 0.02
    uniform = frame_figures(x, np.tile([0.3, -0.1, 0.2], (len(x), 1)), s, h)
    mass = 1000.0 * s ** 3
    assert uniform["kinetic_energy"] == pytest.approx(0.5 * mass * len(x) * 0.14, rel=1e-6)
    assert uniform["fine_energy"] < 1e-12 and uniform["spray_fraction"] == 0.0
    sign = np.where(np.indices((10, 10, 10)).sum(0).reshape(-1) % 2 == 0, 1.0, -1.0)
    checker = frame_figures(x, np.stack([sign, 0 * sign, 0 * sign], -1), s, h)
    assert checker["fine_energy"] == pytest.approx(checker["kinetic_energy"], rel=0.1)
    lone = np.vstack([x, [[0.5, 0.5, 0.5]]])
    f = frame_figures(lone, np.zeros_like(lone), s, h)
    assert f["spray_fraction"] == pytest.approx(1 / len(lone))
    assert SPRAY_NEIGHBOURS == 6
