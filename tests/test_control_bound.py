"""runtime.bench.control_bound / `sphgraph bench control-bound`: the velocity oracle (HR
particles carried by the preview's velocity field) against exact solutions, and end to end on
a tiny demo."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from sphgraph.runtime.bench.control_bound import advect, control_bound, preview_velocity
from sphgraph.runtime.cli import main


def lattice(n, s, origin=0.0):
    a = origin + (np.arange(n) + 0.5) * s
    return np.stack(np.meshgrid(a, a, a, indexing="ij"), -1).reshape(-1, 3)


def test_uniform_velocity_is_interpolated_exactly_and_far_points_take_the_nearest():
    xs = torch.as_tensor(lattice(6, 0.01), dtype=torch.float64)
    vs = torch.tensor([0.3, -1.2, 0.05], dtype=torch.float64).expand(len(xs), 3).clone()
    rng = np.random.default_rng(1)
    x = torch.as_tensor(rng.uniform(0.0, 0.06, (200, 3)))
    u = preview_velocity(xs, vs, x, 0.013)
    assert torch.allclose(u, vs[:200], rtol=0, atol=1e-13)
    # a point with no particle within h gets its nearest particle's velocity
    vs2 = torch.as_tensor(rng.standard_normal(xs.shape))
    far = torch.tensor([[0.2, 0.2, 0.2], [-0.1, 0.03, 0.03]], dtype=torch.float64)
    nearest = torch.cdist(far, xs).argmin(1)
    assert torch.equal(preview_velocity(xs, vs2, far, 0.013), vs2[nearest])


def test_advection_integrates_a_velocity_linear_in_time_exactly_and_stops_at_walls():
    """v(t) = a + b t, uniform in space, on frames 1 ms apart: midpoint steps with u linear in
    time between frames integrate it exactly, x(t) = x0 + a t + b t^2 / 2; a point carried
    into the floor stays on it."""
    a, b = np.array([0.2, -0.5, 0.1]), np.array([0.0, -9.81, 0.0])
    xs = lattice(5, 0.01, origin=0.05)
    frames = [(k * 1e-3, xs, np.broadcast_to(a + b * k * 1e-3, xs.shape).copy())
              for k in range(21)]
    x0 = np.array([[0.07, 0.07, 0.07], [0.075, 0.08, 0.06], [0.07, 0.001, 0.07]])
    out = list(advect(frames, x0, 0.013, lo=[0.0] * 3, hi=[0.2] * 3))
    assert [t for t, _ in out] == [f[0] for f in frames]
    for t, x in out:
        exact = x0[:2] + a * t + 0.5 * b * t * t
        np.testing.assert_allclose(x[:2], exact, rtol=0, atol=1e-12)
    assert out[-1][1][2, 1] == 0.0          # the third point reached the floor and stays on it
    np.testing.assert_allclose(out[-1][1][2, [0, 2]], x0[2, [0, 2]] + a[[0, 2]] * 0.02,
                               atol=1e-12)


@pytest.fixture(scope="module")
def tiny_demo(tmp_path_factory):
    from sphgraph.runtime.demo import run_demo
    out = tmp_path_factory.mktemp("demo")
    run_demo("splash", out, lr="low", hr="low", until=0.1, progress=False, log=lambda *a: None)
    return out


def test_control_bound_end_to_end(tiny_demo, tmp_path, capsys):
    """HR = LR resolution: the oracle carries the HR particles (the preview's own initial
    particles) by the preview's field and stays close to it; the re-run preview only moves a
    few step landings."""
    report = control_bound(tiny_demo, h=[1.0], rate=3, work=tmp_path / "bound",
                           log=lambda *a: None)
    assert set(report["runs"]) == {"hr", "hr_standard", "hr_blended", "hr_guided"}
    o = report["oracle"]["1"]
    assert len(o["series"]["time"]) == 4 and o["series"]["value"][0] == 0.0
    assert 0.0 < o["distance"] < 0.01
    assert 0.0 <= report["preview_rerun_distance"] < 0.01
    assert report["dense_fps"] == pytest.approx(90.0)
    json.dumps(report)
    assert main(["bench", "control-bound", str(tiny_demo), "--h", "1", "--rate", "2",
                 "--out", str(tmp_path / "b.json")]) == 0
    table = capsys.readouterr().out
    assert "oracle h=1 s_LR" in table and "preview re-run" in table
    assert json.loads((tmp_path / "b.json").read_text())["dense_fps"] == pytest.approx(60.0)
    # --h none: only the re-run noise, and the uncontrolled run's distance over it
    assert main(["bench", "control-bound", str(tiny_demo), "--h", "none", "--rate", "2",
                 "--out", str(tmp_path / "n.json")]) == 0
    noise = json.loads((tmp_path / "n.json").read_text())
    assert noise["oracle"] == {}
    rerun, none = noise["preview_rerun_distance"], noise["runs"]["hr"]["distance"]
    if rerun > 0:
        assert noise["uncontrolled_over_rerun"] == pytest.approx(none / rerun)
        assert "uncontrolled HR / preview re-run" in capsys.readouterr().out
    else:
        assert noise["uncontrolled_over_rerun"] is None


def test_control_bound_bad_input_exits_2_with_one_line(tmp_path, capsys):
    for argv in (["bench", "control-bound", str(tmp_path)],
                 ["bench", "control-bound", str(tmp_path), "--h", "0"],
                 ["bench", "control-bound", str(tmp_path), "--h", "x"]):
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "Traceback" not in err, (argv, err)


def test_a_preview_without_velocities_gives_the_noise_but_not_the_oracle(tiny_demo, tmp_path,
                                                                        monkeypatch, capsys):
    """The re-run noise needs positions only: a preview whose /particles has no vx, vy, vz
    (the obstacle scene's) still gets it with --h none; the oracle, which advects by those
    velocities, is a one-line error naming the file."""
    import dataclasses
    import sphgraph.runtime.compare as compare
    real = compare.read_frames

    def positions_only(path):
        for f in real(path):
            yield dataclasses.replace(f, v=None, speed=None)
    monkeypatch.setattr(compare, "read_frames", positions_only)
    assert main(["bench", "control-bound", str(tiny_demo), "--h", "none", "--rate", "2",
                 "--out", str(tmp_path / "n.json")]) == 0
    assert json.loads((tmp_path / "n.json").read_text())["oracle"] == {}
    capsys.readouterr()
    assert main(["bench", "control-bound", str(tiny_demo), "--h", "1", "--rate", "2",
                 "--out", str(tmp_path / "o.json")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "has no vx, vy, vz" in err[0] and "run.mcap" in err[0]


def test_the_jittered_preview_moves_the_lattice_by_at_most_the_jitter(tiny_demo, tmp_path,
                                                                      capsys):
    """--jitter: the preview run again with every emitter's lattice offset by at most jitter
    spacings (the splash's pool and drop), its first frame within that of the demo's preview
    and not equal to it; the uncontrolled run's distance over the jittered preview's."""
    from sphgraph.runtime.compare import read_frames
    from sphgraph.runtime.replay import open_log
    assert main(["bench", "control-bound", str(tiny_demo), "--h", "none", "--rate", "2",
                 "--jitter", "0.001", "--out", str(tmp_path / "j.json")]) == 0
    assert "preview jitter 0.001" in capsys.readouterr().out
    report = json.loads((tmp_path / "j.json").read_text())
    jittered = tiny_demo / "bound" / "lr_jitter" / "run.mcap"
    params = {n["id"]: n["params"] for n in open_log(jittered).graph["nodes"]}
    assert params["pool"]["jitter"] == params["drop"]["jitter"] == 0.001
    x0 = next(read_frames(tiny_demo / "lr" / "run.mcap")).x
    x1 = next(read_frames(jittered)).x
    spacing = 0.01                               # the splash's low level
    moved = np.abs(np.asarray(x1, np.float64) - np.asarray(x0, np.float64))
    assert 0 < moved.max() <= 0.001 * spacing * (1 + 1e-3) + 1e-7
    d = report["preview_jitter_distance"]
    assert d > 0 and report["preview_jitter"] == 0.001
    assert report["uncontrolled_over_jitter"] == pytest.approx(report["runs"]["hr"]["distance"] / d)
    # without --jitter, no jittered run is reported
    assert main(["bench", "control-bound", str(tiny_demo), "--h", "none", "--rate", "2",
                 "--out", str(tmp_path / "n.json")]) == 0
    assert "preview_jitter_distance" not in json.loads((tmp_path / "n.json").read_text())
    capsys.readouterr()
    for bad in ("0.7", "-1"):
        assert main(["bench", "control-bound", str(tiny_demo), "--h", "none", "--jitter",
                     bad]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "--jitter" in err and "Traceback" not in err
