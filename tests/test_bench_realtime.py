"""``sphgraph bench realtime``: fresh runs of the previews against the clock, optionally side by
side with a baseline. What is checked is what the runs did (their steps, their simulated time,
the arms' environments) against an in-process run of the same graph; no wall time is
asserted (a benchmark, never a timed test)."""
import json
import sys

import pytest

from sphgraph.runtime.bench.common import GRAPHS
from sphgraph.runtime.bench.realtime import graph_path, parse_env, parse_graph, realtime, \
    shipped_graphs
from sphgraph.runtime.bench.realtime import summarise as rt_summarise
from sphgraph.runtime.cli import main as cli_main
from sphgraph.runtime.errors import CommandError
from sphgraph.runtime.session import run_graph


def test_rounds_alternate_with_a_baseline_and_run_what_an_in_process_run_does(tmp_path):
    until = 0.02
    expected = run_graph(GRAPHS / "splash_preview.json", until=until, out=tmp_path / "ref",
                         progress=False)
    seen = []
    result = realtime([("splash_preview", until)], rounds=2,
                      baseline_env={"OMP_NUM_THREADS": "1"}, threads=2, log=seen.append)
    rows = result["rows"]
    # baseline first in even rounds, this code first in odd ones
    assert [(r["round"], r["arm"]) for r in rows] == [
        (0, "baseline"), (0, "this"), (1, "this"), (1, "baseline")]
    for r in rows:
        assert r["steps"] == expected.steps and r["time"] == pytest.approx(until, abs=1e-9)
        assert r["particles"] == expected.state["fluid"].n
        assert r["threads"] == (1 if r["arm"] == "baseline" else 2)
        assert r["wall_s"] > 0
    runs = [line for line in seen if "compute probe" not in line]
    assert len(runs) == 4 and all("splash_preview" in line for line in runs)
    probes = result["compute_probe"]
    assert [line.split(":")[0].strip() for line in seen if "compute probe" in line] == \
        ["before", "after"]
    for probe in (probes["before"], probes["after"]):
        assert probe["one_thread_ms"] > 0 and probe["all_threads_ms"] > 0
        assert probe["speedup"] == pytest.approx(probe["one_thread_ms"] /
                                                 probe["all_threads_ms"], rel=1e-2)
    entry = result["summary"]["splash_preview"]
    this = sorted(r["wall_s"] for r in rows if r["arm"] == "this")
    base = [r["wall_s"] for r in rows if r["arm"] == "baseline"]
    assert entry["this"]["wall_s_min"] == this[0] and entry["this"]["wall_s_max"] == this[-1]
    assert entry["this"]["realtime_median"] == pytest.approx(until / (sum(this) / 2))
    assert entry["this"]["rounds_realtime"] == sum(1 for w in this if w <= until)
    pairs = [t / b for t, b in zip([r["wall_s"] for r in rows if r["arm"] == "this"], base)]
    assert len(pairs) == 2
    assert entry["ratio_median"] == pytest.approx(sum(pairs) / 2)
    assert (entry["ratio_min"], entry["ratio_max"]) == (min(pairs), max(pairs))
    assert result["arms"]["baseline"]["env"] == {"OMP_NUM_THREADS": "1"}
    assert result["arms"]["baseline"]["threads"] == [1] and result["arms"]["this"]["threads"] == [2]


def test_the_cli_writes_the_result_and_a_baseline_interpreter_runs_its_own_graphs(
        tmp_path, capsys, monkeypatch):
    import shutil
    import sphgraph.runtime.bench.realtime as rt
    assert shipped_graphs(sys.executable) == GRAPHS
    theirs = tmp_path / "their_graphs"
    theirs.mkdir()
    shutil.copy(GRAPHS / "hydrostatic.json", theirs / "hydrostatic.json")
    monkeypatch.setattr(rt, "shipped_graphs", lambda python: theirs)
    out = tmp_path / "realtime.json"
    code = cli_main(["bench", "realtime", "--graphs", "hydrostatic:0.005", "--rounds", "1",
                     "--baseline-python", sys.executable, "--out", str(out), "--json"])
    assert code == 0
    printed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    written = json.loads(out.read_text())
    assert printed == written and written["complete"] is True
    assert [r["arm"] for r in written["rows"]] == ["baseline", "this"]
    assert written["rows"][0]["steps"] == written["rows"][1]["steps"] > 0
    arms = written["arms"]
    assert arms["baseline"]["python"] == sys.executable
    assert arms["baseline"]["graphs"]["hydrostatic"] == str(theirs / "hydrostatic.json")
    assert arms["this"]["graphs"]["hydrostatic"] == str(GRAPHS / "hydrostatic.json")


def test_the_summary_pairs_rounds_and_takes_medians():
    """Synthetic rows, out of order, three rounds (a median is not a mean), one round of the
    baseline missing: the pairs are matched by round."""
    def row(arm, k, wall):
        return {"graph": "g", "arm": arm, "round": k, "steps": 10, "time": 0.3,
                "wall_s": wall, "particles": 5}
    rows = [row("this", 2, 0.2), row("baseline", 0, 0.5), row("this", 0, 0.25),
            row("baseline", 2, 0.4), row("this", 1, 0.9), row("baseline", 3, 1.0)]
    table = rt_summarise(rows, ["g"], ["baseline", "this"])["g"]
    assert table["this"]["wall_s_median"] == 0.25
    assert table["this"]["realtime_median"] == pytest.approx(0.3 / 0.25)
    assert table["this"]["rounds_realtime"] == 2          # 0.2 and 0.25 <= 0.3
    assert table["baseline"]["wall_s_min"] == 0.4 and table["baseline"]["wall_s_max"] == 1.0
    # rounds 0 and 2 are the pairs: 0.25 / 0.5 and 0.2 / 0.4
    assert table["ratio_median"] == pytest.approx(0.5)
    assert table["ratio_min"] == pytest.approx(0.5) and table["ratio_max"] == pytest.approx(0.5)
    one = rt_summarise(rows, ["g"], ["this"])["g"]
    assert "ratio_median" not in one and one["this"]["rounds"] == 3


def test_a_failing_round_leaves_the_earlier_rounds_in_the_output(tmp_path, monkeypatch):
    import sphgraph.runtime.bench.realtime as rt
    calls = []

    def fake_run(python, graph, until, env, device=None, arm="this"):
        calls.append(arm)
        if len(calls) > 2:
            raise CommandError(f"{graph} ({arm}): the run failed (exit 1): boom")
        return {"steps": 3, "time": until, "wall_s": 0.1, "particles": 7, "threads": 2}

    monkeypatch.setattr(rt, "run_once", fake_run)
    out = tmp_path / "partial.json"
    with pytest.raises(CommandError, match="boom"):
        realtime([("hydrostatic", 0.01)], rounds=3, baseline_env={"X": "1"}, out=out,
                 log=lambda *a: None)
    partial = json.loads(out.read_text())
    assert partial["complete"] is False
    assert [(r["round"], r["arm"]) for r in partial["rows"]] == [(0, "baseline"), (0, "this")]


def test_graph_names_end_times_and_bad_options():
    assert parse_graph("splash_preview:0.3") == ("splash_preview", 0.3)
    assert parse_graph("splash_preview") == ("splash_preview", None)
    assert parse_graph("runs/a.json") == ("runs/a.json", None)
    assert graph_path("splash_preview", GRAPHS) == GRAPHS / "splash_preview.json"
    assert graph_path("splash_preview.json", GRAPHS) == GRAPHS / "splash_preview.json"
    with pytest.raises(CommandError, match="must be a number"):
        parse_graph("splash_preview:soon")
    with pytest.raises(CommandError, match="positive"):
        parse_graph("splash_preview:-1")
    with pytest.raises(CommandError, match="did you mean 'splash_preview'"):
        graph_path("splsh_preview", GRAPHS)
    # a path with a folder is that file or an error, never the shipped graph of its name
    with pytest.raises(CommandError, match="no graph file 'no/such/splash_preview.json'"):
        graph_path("no/such/splash_preview.json", GRAPHS)
    assert parse_graph("a:b/g.json") == ("a:b/g.json", None)
    assert parse_graph("dir/g.json:0.5") == ("dir/g.json", 0.5)
    with pytest.raises(CommandError, match="KEY=VALUE"):
        parse_env(["OMP_NUM_THREADS"])
    assert parse_env(["A=1", "B="]) == {"A": "1", "B": ""}


def test_bad_input_is_one_line_and_exit_2(capsys, tmp_path):
    assert cli_main(["bench", "realtime", "--graphs", "nope"]) == 2
    assert cli_main(["bench", "realtime", "--rounds", "0", "--graphs", "hydrostatic"]) == 2
    assert cli_main(["bench", "realtime", "--baseline-python", str(tmp_path / "none")]) == 2
    broken = tmp_path / "broken.json"
    broken.write_text("{")
    assert cli_main(["bench", "realtime", "--graphs", str(broken), "--rounds", "1"]) == 2
    assert cli_main(["bench", "realtime", "--baseline-python", "/bin/echo"]) == 2
    assert cli_main(["bench", "realtime", "--graphs", "hydrostatic:0.1,hydrostatic:0.2"]) == 2
    assert cli_main(["bench", "realtime", "--threads", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 7 and all(line.startswith("error: ") for line in err), err
    assert "no shipped graph" in err[0] and "--rounds" in err[1] and "cannot start" in err[2]
    assert "the run failed (exit 2)" in err[3] and "(this)" in err[3]
    assert "did not print sphgraph's graphs folder" in err[4]
    assert "given twice" in err[5] and "--threads" in err[6]


def test_the_compute_probe_times_one_thread_and_all_and_restores_the_count():
    import torch

    from sphgraph.runtime.bench.common import compute_probe, describe_probe
    before = torch.get_num_threads()
    probe = compute_probe(repeats=2)
    assert torch.get_num_threads() == before == probe["threads"]
    assert probe["one_thread_ms"] > 0 and probe["all_threads_ms"] > 0
    assert f"{probe['speedup']:.2f}x" in describe_probe(probe)
