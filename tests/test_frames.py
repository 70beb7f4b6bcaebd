"""Sampling clocks (nodes/frames.py): a landing clock asks the stepper for every k / rate and
is due there; one with ``land`` false asks for nothing and is due at the first time at or after
each k / rate. Then in runs: a probe and the keyframe recorder with ``land`` false sample at
the run's own steps (fewer steps, the same cadence), and an HR run still lands on keyframes
taken that way."""
import json
import math

import pytest

from sphgraph.graph.loader import graph_from_dict
from sphgraph.nodes.frames import FrameClock
from sphgraph.runtime.mcap_read import read_messages, recover_messages
from sphgraph.runtime.session import run_graph
from tests.conftest import ROOT
from tests.helpers import resolved


def first_at_or_after(times, rate):
    """The sample times a non-landing clock takes from the step times ``times``, from the rule
    itself: for every k / rate up to the last time, the first time at or after it (within
    1e-12); each time once."""
    taken = []
    k = 0
    while k / rate <= times[-1] + 1e-12:
        t = min(t for t in times if t >= k / rate - 1e-12)
        if t not in taken:
            taken.append(t)
        k += 1
    return taken


def test_a_landing_clock_asks_for_every_frame_time_and_is_due_there():
    c = FrameClock(100.0)
    assert c.next_event(0.0) == pytest.approx(0.01)
    assert c.due(0.0) and not c.due(0.004) and c.next_event(0.004) == pytest.approx(0.01)
    assert c.due(0.01) and not c.due(0.01)               # once a frame
    assert c.next_event(0.01) == pytest.approx(0.02)


def test_a_clock_that_does_not_land_asks_for_nothing_and_takes_the_next_step():
    steps = [0.0, 0.004, 0.008, 0.012, 0.016, 0.02, 0.024, 0.041, 0.045]
    c = FrameClock(100.0, land=False)
    taken = [t for t in steps if c.due(t)]
    assert all(math.isinf(c.next_event(t)) for t in steps)
    assert taken == first_at_or_after(steps, 100.0) == [0.0, 0.012, 0.02, 0.041]


def _hydrostatic_with_gauge(land):
    spec = json.loads((ROOT / "graphs" / "hydrostatic.json").read_text())
    spec["nodes"].append({"id": "gauges", "type": "probe.water_height",
                          "params": {"gauges": [[0.05, 0.05]], "rate": 1000, "land": land}})
    spec["edges"].append({"from": "state.fluid", "to": "gauges.particles"})
    for n in spec["nodes"]:
        if n["id"] == "solver":
            n["params"]["fixed_dt"] = 1.5e-4        # does not divide the 1 ms sample interval
    return graph_from_dict(spec, f"gauge_{land}")


def test_a_probe_that_does_not_land_samples_at_the_runs_own_steps(tmp_path):
    landed = run_graph(_hydrostatic_with_gauge(True), out=tmp_path / "a", until=0.003,
                       progress=False)
    free = run_graph(_hydrostatic_with_gauge(False), out=tmp_path / "b", until=0.003,
                     progress=False)
    times = [m["time"] for _, _, m in read_messages(tmp_path / "a" / "run.mcap",
                                                    "/metrics/gauges")]
    assert times == pytest.approx([0.0, 0.001, 0.002, 0.003])
    # without the landings: the 0.15 ms steps alone, 20 to the end
    assert free.steps == 20 and landed.steps > free.steps
    steps = [1.5e-4 * n for n in range(21)]
    times = [m["time"] for _, _, m in read_messages(tmp_path / "b" / "run.mcap",
                                                    "/metrics/gauges")]
    assert times == pytest.approx(first_at_or_after(steps, 1000.0), abs=1e-12)
    assert times == pytest.approx([0.0, 0.00105, 0.0021, 0.003], abs=1e-12)


IMPACT = [{"x": [0.1, 0.06, 0.1], "radius": 0.03, "weight": 1.0}]


def test_keyframes_that_do_not_land_are_landed_on_by_the_hr_run(tmp_path):
    g = resolved(ROOT / "graphs" / "splash_preview.json")
    for n in g["nodes"]:
        if n["id"] == "place":
            n["params"] = {"strategy": "points", "points": IMPACT}
        if n["id"] == "record":
            n["params"].update(rate=300.0, land=False)
    lr = run_graph(graph_from_dict(g, "lr"), out=tmp_path / "lr", until=0.02, progress=False)
    path = tmp_path / "lr" / "run.mcap"
    kf = [t for _, t, _ in recover_messages(path, "/keyframes")]
    # the preview's step times (DFSPH logs each step's statistics), and the end
    steps = [t for _, t, _ in recover_messages(path, "/solver/stats")] + [0.02]
    assert len(steps) == lr.steps + 1
    assert kf == pytest.approx(first_at_or_after(steps, 300.0), abs=1e-12)
    assert len(kf) >= 5 and sum(abs(t * 300 - round(t * 300)) > 1e-6 for t in kf) >= 3
    hr = resolved(ROOT / "graphs" / "splash_controlled.json")
    for n in hr["nodes"]:
        if n["id"] == "place":
            n["params"] = {"strategy": "points", "points": IMPACT}
        if n["id"] == "match":
            n["params"]["keyframes"] = str(path)
    run_graph(graph_from_dict(hr, "hr"), out=tmp_path / "hr", until=0.02, progress=False)
    logged = [t for _, t, _ in recover_messages(tmp_path / "hr" / "run.mcap",
                                                "/control/residuals")]
    assert logged == pytest.approx(kf[1:], abs=1e-12)
