"""The command line as a user runs it: a subprocess, its exit code, its lines."""
import json
import os
import subprocess
import sys

import pytest
from mcap.reader import make_reader

from tests.conftest import ROOT


def sphgraph(*args, cwd=ROOT):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run([sys.executable, "-m", "sphgraph.runtime.cli", *map(str, args)], cwd=cwd,
                          capture_output=True, text=True, env=env, timeout=600)


@pytest.mark.parametrize("graph,topics", [
    ("dam_break", {"/particles", "/metrics/front"}),
    ("splash", {"/particles", "/solver/stats"}),   # DFSPH logs its iterations
])
def test_run_writes_mcap_with_particles_and_metadata(graph, topics, tmp_path):
    out = tmp_path / graph
    r = sphgraph("run", f"graphs/{graph}.json", "--out", out, "--until", "0.05", "--profile")
    assert r.returncode == 0, r.stderr
    assert "ms/step" in r.stdout and "ms/call" in r.stdout   # the --profile table
    assert "Traceback" not in r.stderr
    with open(out / "run.mcap", "rb") as f:
        reader = make_reader(f)
        s = reader.get_summary()
        names = {c.topic for c in s.channels.values()}
        assert names == topics
        schemas = {s.schemas[c.schema_id].name for c in s.channels.values()
                   if c.topic == "/particles"}
        assert schemas == {"foxglove.PointCloud"}
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    graph_json = json.loads(meta["sphgraph"]["graph"])
    assert graph_json["name"] == graph
    assert meta["sphgraph"]["version.torch"] and meta["sphgraph"]["device"] == "cpu"
    if graph == "dam_break":
        lines = (out / "front.csv").read_text().splitlines()
        assert lines[0] == "time,x_front,T,Z" and len(lines) > 5


def test_set_is_recorded_in_the_resolved_graph(tmp_path):
    r = sphgraph("run", "graphs/splash.json", "--set", "res.level=medium", "--set",
                 "particles.fps=100", "--out", tmp_path, "--until", "0.01", "--quiet")
    assert r.returncode == 0, r.stderr
    with open(tmp_path / "run.mcap", "rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    g = json.loads(meta["sphgraph"]["graph"])
    params = {n["id"]: n["params"] for n in g["nodes"]}
    assert params["res"]["level"] == "medium" and params["particles"]["fps"] == 100


BROKEN = {
    "schema_version": 1,
    "nodes": [
        {"id": "col", "type": "emit.fluid_bx", "params": {}},
        {"id": "tank", "type": "boundary.box_tank", "params": {"lo": [0, 0, 0], "hii": [1, 1, 1]}},
        {"id": "nb", "type": "neighbours.search", "params": {"max_neighbors": -3}},
        {"id": "nb", "type": "force.gravity"},
        {"id": "g", "type": "force.gravity"},
        {"id": "out", "type": "output.particles"},
    ],
    "edges": [
        {"from": "g.accel", "to": "out.particles"},
        {"from": "state.fluid", "to": "nb.particle"},
    ],
    "state": {"fluid": {"init": "tank.boundary", "next": "g.accel"}},
}


def test_validate_reports_every_problem_one_line_each_and_exits_2(tmp_path):
    path = tmp_path / "broken.json"
    path.write_text(json.dumps(BROKEN))
    r = sphgraph("validate", path)
    assert r.returncode == 2
    assert "Traceback" not in r.stderr
    lines = r.stderr.strip().splitlines()
    text = "\n".join(lines)
    assert all(str(path) in ln for ln in lines)
    assert "unknown node type 'emit.fluid_bx' (did you mean 'emit.fluid_box'?)" in text
    assert "param 'hii': unknown parameter (did you mean 'hi'?)" in text
    assert "node 'nb' param 'max_neighbors'" in text
    assert "node 'nb': duplicate node id" in text
    assert "type mismatch: g.accel is VectorField, out.particles expects Particles" in text
    assert "state 'fluid': init is Boundary but next is VectorField" in text
    assert len(lines) >= 6


@pytest.mark.parametrize("content,needle", [
    ('{"nodes": [', "malformed JSON"),
    ('[1, 2]', "a graph file is a JSON object"),
])
def test_malformed_files_get_one_line_and_exit_2(tmp_path, content, needle):
    path = tmp_path / "g.json"
    path.write_text(content)
    r = sphgraph("run", path)
    assert r.returncode == 2 and needle in r.stderr and "Traceback" not in r.stderr


def test_missing_file_and_bad_set_and_bad_device(tmp_path):
    r = sphgraph("run", tmp_path / "none.json")
    assert r.returncode == 2 and "no such graph file" in r.stderr
    r = sphgraph("run", "graphs/splash.json", "--set", "pol.spacing=0.1")
    assert r.returncode == 2 and "no node 'pol' (did you mean 'pool'?)" in r.stderr
    r = sphgraph("run", "graphs/splash.json", "--set", "res.level=ultra")
    assert r.returncode == 2 and "node 'res' param 'level'" in r.stderr
    r = sphgraph("run", "graphs/splash.json", "--device", "tpu")
    assert r.returncode == 2 and "--device tpu" in r.stderr


def test_cycle_is_a_clear_error(tmp_path):
    g = {"nodes": [{"id": "a", "type": "integrate.symplectic_euler"},
                   {"id": "out", "type": "output.particles"}],
         "edges": [{"from": "a.particles", "to": "a.particles"},
                   {"from": "a.particles", "to": "out.particles"}]}
    path = tmp_path / "cycle.json"
    path.write_text(json.dumps(g))
    r = sphgraph("validate", path)
    assert r.returncode == 2 and "cycle: a -> a" in r.stderr


def test_plan_shows_pruned_nodes(tmp_path, graphs_dir):
    g = json.loads((graphs_dir / "splash.json").read_text())
    g["nodes"].append({"id": "spare_eos", "type": "eos.linear", "params": {}})
    g["edges"] += [{"from": "state.fluid", "to": "spare_eos.particles"},
                   {"from": "density.density", "to": "spare_eos.density"}]
    path = tmp_path / "g.json"
    path.write_text(json.dumps(g))
    r = sphgraph("plan", path)
    assert r.returncode == 0, r.stderr
    assert "spare_eos" in r.stdout and "<- pruned" in r.stdout
    r = sphgraph("run", path, "--until", "0.01", "--profile", "--quiet")
    assert r.returncode == 0
    row = next(ln for ln in r.stdout.splitlines() if ln.startswith("spare_eos"))
    assert "pruned" in row


def test_schema_and_nodes_commands():
    r = sphgraph("schema")
    assert r.returncode == 0 and json.loads(r.stdout)["title"] == "sphgraph graph file"
    r = sphgraph("nodes")
    assert r.returncode == 0
    for t in ("emit.fluid_box", "solver.wcsph", "neighbours.search", "probe.dam_front"):
        assert t in r.stdout
    r = sphgraph("nodes", "--json")
    types = {t["type"] for t in json.loads(r.stdout)}
    assert "integrate.symplectic_euler" in types


def test_run_json_summary_and_progress_lines(tmp_path, capsys):
    """``run --json``: one JSON object on stdout that agrees with the log; ``--progress-lines``:
    plain progress lines on stderr whose simulated time only grows, up to the end."""
    import torch
    from sphgraph.runtime.cli import main as cli_main
    from sphgraph.runtime.mcap_read import read_messages
    from sphgraph.runtime.progress import parse_progress
    code = cli_main(["run", "graphs/dam_break.json", "--set", "res.low=0.0125", "--until", "0.02",
                     "--out", str(tmp_path), "--quiet", "--json", "--progress-lines", "1e-9"])
    assert code == 0
    cap = capsys.readouterr()
    out = cap.out.strip().splitlines()
    assert len(out) == 1
    summary = json.loads(out[0])
    # the column 0.1 x 0.1 x 0.05 m at a 0.0125 m lattice holds 8 x 8 x 4 particles
    assert summary["particles"] == 256 and summary["graph"] == "dam_break"
    assert summary["time"] == pytest.approx(0.02, abs=1e-12)
    assert summary["threads"] == torch.get_num_threads()
    progress = [parse_progress(ln) for ln in cap.err.splitlines() if ln.startswith("progress: ")]
    assert len(progress) == summary["steps"]          # a line every step at this interval
    assert [p["step"] for p in progress] == list(range(1, summary["steps"] + 1))
    times = [p["t"] for p in progress]
    assert times == sorted(times) and times[-1] == pytest.approx(0.02, abs=1e-6)
    # the front probe logs at 200 per second: one row per 5 ms of simulated time, both ends in
    fronts = [t for _, t, _ in read_messages(tmp_path / "run.mcap", "/metrics/front")]
    assert fronts[0] == 0.0 and fronts[-1] == pytest.approx(0.02, abs=1e-9)


def test_run_json_on_a_blow_up_says_where(tmp_path, capsys):
    from sphgraph.runtime.cli import main as cli_main
    code = cli_main(["run", "graphs/dam_break.json", "--set", "solver.fixed_dt=0.01", "--until",
                     "1", "--out", str(tmp_path), "--quiet", "--json"])
    assert code == 3
    data = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert data["status"] == "blow-up" and data["steps"] >= 1
    assert f"numerical blow-up at step {data['steps']} (t = {data['time']:.6g} s)" \
        in data["error"]
