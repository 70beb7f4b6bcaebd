"""Pressure sensors (``probe.pressure``): the Shepard-normalised SPH interpolation against fields
whose values are known everywhere (a constant, a linear field on a lattice, where symmetry makes
the interpolation exact at lattice points and cell centres), dry and half-wet points, and the
node's log against the logged particles' own pressure at the same instants."""
from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from sphgraph.nodes.probes import PressureProbe, sensor_pressure
from sphgraph.runtime.mcap_read import read_messages
from sphgraph.runtime.replay import open_log
from tests.helpers import fluid_box

ROOT = Path(__file__).resolve().parent.parent
S = 0.01
P = fluid_box((0.0, 0.0, 0.0), (0.2, 0.2, 0.2), S)           # lattice points at (k + 1/2) S


def read(field, points, min_occupancy=0.1):
    return sensor_pressure(P, field, torch.tensor(points, dtype=torch.float64), min_occupancy)


def test_a_constant_field_reads_the_constant_wherever_it_is_wet():
    points = [(0.105, 0.105, 0.105), (0.1234, 0.0871, 0.1502), (0.0, 0.105, 0.105),
              (0.105, 0.2, 0.105), (0.1, 0.1, 0.1)]
    value, occupancy = read(torch.full((P.n,), 1234.5), points)
    assert value.numpy() == pytest.approx([1234.5] * 5, rel=1e-12)
    assert float(occupancy[0]) == pytest.approx(1.0, rel=1e-6)     # at a particle: the mass rule
    assert float(occupancy[4]) == pytest.approx(1.0, abs=0.03)     # between particles
    assert float(occupancy[2]) == pytest.approx(0.5, abs=0.02)     # on a face: half the kernel


def test_a_linear_field_is_exact_at_symmetric_points_and_close_between():
    y = P.x[:, 1].double()
    field = 5000.0 - 9810.0 * y                                  # rho g (H - y) with H = 0.51 m
    exact = [(0.105, 0.105, 0.105), (0.1, 0.1, 0.1), (0.105, 0.08, 0.115)]   # particle, corners
    value, _ = read(field, exact)
    ref = 5000.0 - 9810.0 * torch.tensor([p[1] for p in exact], dtype=torch.float64)
    assert value.numpy() == pytest.approx(ref.numpy(), rel=1e-7)   # float32 positions
    g = torch.Generator().manual_seed(1)
    anywhere = (0.06 + 0.08 * torch.rand(20, 3, generator=g, dtype=torch.float64)).tolist()
    value, _ = read(field, anywhere)
    ref = 5000.0 - 9810.0 * torch.tensor([p[1] for p in anywhere], dtype=torch.float64)
    assert np.abs(value.numpy() - ref.numpy()).max() < 0.002 * 9810.0 * 0.2


def test_a_dry_sensor_reads_zero():
    value, occupancy = read(torch.full((P.n,), 100.0), [(0.1, 0.5, 0.1), (0.1, 0.2 + S, 0.1)],
                            min_occupancy=0.1)
    assert value.tolist() == [0.0, 0.0]
    assert float(occupancy[0]) == 0.0 and float(occupancy[1]) < 0.1


def test_the_probe_logs_the_interpolated_pressure_of_each_frame(tmp_path):
    """The hydrostatic tank logs its particles' pressure (output.particles); the probe's rows
    at the frames' times are the interpolation of those frames."""
    from sphgraph.runtime.session import run_graph

    spec = json.loads((ROOT / "graphs" / "hydrostatic.json").read_text())
    sensors = [[0.05, 0.03, 0.05], [0.05, 0.07, 0.05], [0.02, 0.05, 0.08], [0.05, 0.5, 0.05]]
    spec["nodes"].append({"id": "sensors", "type": "probe.pressure",
                          "params": {"points": sensors, "names": ["deep", "shallow", "side",
                                                                  "air"], "rate": 200}})
    spec["edges"] += [{"from": "state.fluid", "to": "sensors.particles"},
                      {"from": "solver.pressure", "to": "sensors.pressure"}]
    path = tmp_path / "g.json"
    path.write_text(json.dumps(spec))
    run_graph(path, ["particles.fps=200"], out=tmp_path / "out", until=0.05, progress=False)
    rows = {round(m["time"], 9): m for _, _, m in read_messages(tmp_path / "out" / "run.mcap",
                                                                "/metrics/pressure")}
    frames = list(open_log(tmp_path / "out" / "run.mcap").messages("/particles"))
    assert len(rows) == 11 and len(frames) >= 10
    compared = 0
    for pc in frames:
        row = rows.get(round(pc.time, 9))
        if row is None:
            continue
        frame = replace(fluid_box((0.0, 0.0, 0.0), (0.1, 0.1, 0.1), S),
                        x=torch.from_numpy(np.asarray(pc.positions)))
        ref, _ = sensor_pressure(frame, torch.from_numpy(pc.fields["pressure"]),
                                 torch.tensor(sensors, dtype=torch.float64), 0.1)
        got = [row[k] for k in ("deep", "shallow", "side", "air")]
        assert got == pytest.approx(ref.tolist(), rel=1e-5, abs=1e-3)
        assert row["air"] == 0.0
        compared += 1
    assert compared >= 10
    assert rows[0.05]["deep"] > rows[0.05]["shallow"] > 0          # deeper is higher
    assert (tmp_path / "out" / "pressure.csv").read_text().splitlines()[0] == \
        "time,deep,shallow,side,air"


def test_sensor_parameters_are_checked():
    with pytest.raises(ValueError, match="names for"):
        PressureProbe.Params(points=[(0, 0, 0), (1, 1, 1)], names=["a"])
    with pytest.raises(ValueError, match="distinct"):
        PressureProbe.Params(points=[(0, 0, 0), (1, 1, 1)], names=["a", "a"])


def test_the_sensors_search_reads_the_same_by_every_backend(monkeypatch):
    """On the CPU the particles are searched against the sensors by the native search and the
    pairs sorted by sensor; elsewhere the sensors search the particles by brute force (every
    distance at once), beyond BRUTE_PAIRS sensor-particle pairs by the cell list: the same
    pairs in the same order each way, so the same values bit for bit, on and off the lattice,
    wet and dry."""
    import sphgraph.nodes.probes as probes
    assert probes.auto_backend(torch.device("cpu"))[0] == "native"
    g = torch.Generator().manual_seed(5)
    points = (torch.rand(40, 3, generator=g, dtype=torch.float64) * 0.3 - 0.05).tolist()
    field = torch.randn(P.n, generator=g) * 1e3
    native = read(field, points)
    monkeypatch.setattr(probes, "auto_backend", lambda device: ("cell_list", ""))
    brute = read(field, points)
    monkeypatch.setattr(probes, "BRUTE_PAIRS", 0)
    cells = read(field, points)
    for other in (brute, cells):
        assert torch.equal(native[0], other[0]) and torch.equal(native[1], other[1])
    assert bool((brute[1] == 0).any()) and bool((brute[1] > 0.5).any())   # dry and wet ones


def test_the_sensor_pairs_are_the_brute_force_pairs_in_its_order():
    """sensor_pairs (native: particles against sensors, then sorted by sensor) against the
    brute force's (sensor, particle) pairs: on a jittered lattice with sensors on particles,
    between them and far from all; and on a grid of 1/64 m (every coordinate and distance
    exact in float32) with sensors at exactly the radius from particles (a tie: not a pair)
    and just inside it."""
    from sphgraph.nodes.probes import sensor_pairs
    from sphgraph.nodes.search import radius_pairs
    g = torch.Generator().manual_seed(11)
    x = (P.x + 1e-3 * torch.randn(P.x.shape, generator=g)).float()
    h = P.support
    pts = torch.cat([x[:3].double(), (x[5:9].double() + 0.5 * P.spacing),
                     torch.tensor([[5.0, 5.0, 5.0]], dtype=torch.float64)])
    k, j = sensor_pairs(pts, x, h)
    bk, bj = radius_pairs(pts.float(), x, h, backend="brute")
    assert k.numel() > 100 and torch.equal(k, bk) and torch.equal(j, bj)
    ax = torch.arange(12, dtype=torch.float32) / 64
    grid = torch.stack(torch.meshgrid(ax, ax, ax, indexing="ij"), -1).reshape(-1, 3)
    h = 3 / 64
    pts = torch.tensor([[3 / 64, 3 / 64, 3 / 64], [6 / 64 + 3 / 64, 5 / 64, 5 / 64],
                        [2.5 / 64, 7 / 64, 4 / 64]], dtype=torch.float64)
    k, j = sensor_pairs(pts, grid, h)
    bk, bj = radius_pairs(pts.float(), grid, h, backend="brute")
    assert torch.equal(k, bk) and torch.equal(j, bj)
    d2 = ((grid[j].double() - pts[k]) ** 2).sum(1)
    ties = ((grid.double()[None] - pts[:, None]) ** 2).sum(-1) == h * h
    assert bool(ties.any()) and bool((d2 < h * h).all())          # ties exist, none is a pair
