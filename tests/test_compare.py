"""runtime.compare / `sphgraph compare`: distance of HR runs from their LR preview.

Runs are built by hand with McapOutput (lattices of particles in a tank, uniform velocity
fields, keyframes sampled with the control sampler), so every expected value is known.
"""
from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from sphgraph.nodes.schemas import POINTCLOUD_SCHEMA, SCENEUPDATE_SCHEMA, pointcloud_message, \
    scene_update_spheres
from sphgraph.runtime import compare
from sphgraph.runtime.cli import main
from sphgraph.runtime.compare import compare_runs, side_by_side, side_by_side_size
from sphgraph.runtime.errors import CommandError
from sphgraph.runtime.mcap_output import McapOutput

TANK = ([0.0, 0.0, 0.0], [0.2, 0.2, 0.2])
FPS = 30.0
KEYFRAME_SCHEMA = {"title": "sphgraph.control.Keyframe", "type": "object"}


def lattice(lo, hi, s):
    axes = [a + (np.arange(int(math.floor((b - a) / s + 1e-6))) + 0.5) * s for a, b in zip(lo, hi)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)


def graph(spacing, tank=TANK, name="synthetic"):
    nodes = [{"id": "fluid", "type": "emit.fluid_box", "params": {"spacing": spacing}}]
    if tank is not None:
        nodes.append({"id": "tank", "type": "boundary.box_tank",
                      "params": {"lo": tank[0], "hi": tank[1]}})
    return {"schema_version": 1, "name": name, "nodes": nodes, "edges": []}


def write_run(d: Path, frames, spacing, *, points=None, keyframe_times=None, tank=TANK,
              particles=True):
    """frames: [(t, x (N, 3), v (N, 3))]; points: (centres (K, 3), radius) recorded as
    /keyframes (at ``keyframe_times``, default the frame times; D1 sampled from the frame at
    or before) and /match_points."""
    from sphgraph.nodes.control.points import make_points
    from sphgraph.nodes.control.sampling import sample_points
    d.mkdir(parents=True, exist_ok=True)
    with McapOutput(d, {"graph": json.dumps(graph(spacing, tank))}) as out:
        pc = out.channel("/particles", "foxglove.PointCloud", POINTCLOUD_SCHEMA) if particles \
            else out.channel("/other", "foxglove.PointCloud", POINTCLOUD_SCHEMA)
        kf = mp = None
        if points is not None:
            kf = out.channel("/keyframes", "sphgraph.control.Keyframe", KEYFRAME_SCHEMA)
            mp = out.channel("/match_points", "foxglove.SceneUpdate", SCENEUPDATE_SCHEMA)
        ktimes = [] if points is None else sorted(
            keyframe_times if keyframe_times is not None else [f[0] for f in frames])
        events = sorted([(t, 0, i) for i, (t, _, _) in enumerate(frames)]
                        + [(t, 1, None) for t in ktimes])
        for t, kind, i in events:
            if kind == 0:
                _, x, v = frames[i]
                x, v = np.asarray(x, np.float32), np.asarray(v, np.float32)
                pc.write(t, pointcloud_message(t, {
                    "x": x[:, 0], "y": x[:, 1], "z": x[:, 2],
                    "speed": np.linalg.norm(v, axis=1), "vx": v[:, 0], "vy": v[:, 1],
                    "vz": v[:, 2], "id": np.arange(len(x), dtype=np.float32)}))
                if mp is not None:
                    mp.write(t, scene_update_spheres(t, "match_points", points[0],
                                                     2 * points[1]))
            else:
                j = max(k for k, f in enumerate(frames) if f[0] <= t + 1e-12)
                _, x, v = frames[j]
                p = make_points(points[0], points[1], 1.0, "cpu")
                s = sample_points(p, torch.as_tensor(np.asarray(x, np.float32)),
                                  torch.as_tensor(np.asarray(v, np.float32)))
                kf.write(t, {"time": t, "step": 0, "count": p.k, "x": p.x.tolist(),
                             "radius": p.radius.tolist(), "weight": p.weight.tolist(),
                             "sigma_factor": 0.5, "d1": s.d1.tolist(), "d2": s.d2.tolist(),
                             "sparse": s.sparse.tolist()})
    return d / "run.mcap"


def steady(x, v, n=3):
    """n frames at 0, 1/30, ... of the same particles."""
    return [(i / FPS, x, np.broadcast_to(np.asarray(v, np.float32), x.shape).copy()) for i in range(n)]


POINTS = (np.array([[0.06, 0.06, 0.06], [0.1, 0.08, 0.1], [0.14, 0.05, 0.12],
                    [0.1, 0.19, 0.1]]),  # the last one is in the air: sparse
          0.025)


def test_identical_runs_give_zero(tmp_path):
    x = lattice([0.02, 0.02, 0.02], [0.18, 0.1, 0.18], 0.01)
    rng = np.random.default_rng(0)
    frames = [(i / FPS, x + 0.002 * rng.standard_normal(x.shape),
               rng.standard_normal(x.shape)) for i in range(3)]
    lr = write_run(tmp_path / "lr", frames, 0.01, points=POINTS)
    (tmp_path / "hr").mkdir()
    hr = shutil.copy(lr, tmp_path / "hr" / "run.mcap")
    r = compare_runs(lr, {"copy": hr})
    run = r["runs"]["copy"]
    assert run["distance"] == 0.0 and run["distance_max"] == 0.0
    assert run["distance_series"]["value"] == [0.0, 0.0, 0.0]
    assert run["match_velocity_error"] == pytest.approx(0.0, abs=1e-9)
    assert run["match_source"] == {"keyframe": 3, "sampled": 0}
    assert run["match_samples"] == 3 * 3   # the point in the air is sparse
    assert r["self_check"]["distance"] == 0.0
    assert r["self_check"]["match_velocity_error"] == pytest.approx(0.0, abs=1e-9)
    assert r["lr"]["spacing"] == 0.01 and r["lr"]["spacing_source"] == "graph"
    assert r["grid"]["domain_source"] == "tank" and r["grid"]["sigma"] == 0.01
    json.dumps(r)   # JSON-ready


def slab_expected(d, T, sigma):
    """(2/T) int_{-d/2}^{d/2} f(y) dy, f the Gaussian-smoothed slab indicator of thickness T."""
    y = np.linspace(-d / 2, d / 2, 2001)
    f = 0.5 * (np.vectorize(math.erf)((y + T / 2) / (math.sqrt(2) * sigma))
               - np.vectorize(math.erf)((y - T / 2) / (math.sqrt(2) * sigma)))
    return 2.0 / T * np.trapezoid(f, y)


def test_shifted_slab_matches_the_analytic_distance(tmp_path):
    s, T = 0.01, 0.06
    x = lattice([0.0, 0.04, 0.0], [0.2, 0.04 + T, 0.2], s)   # fills the tank in x and z
    lr = write_run(tmp_path / "lr", steady(x, 0.0), s)
    hrs = {}
    for d in (0.002, 0.005, 0.008):
        hrs[f"d={d}"] = write_run(tmp_path / f"hr{d}", steady(x + [0.0, d, 0.0], 0.0), s)
    r = compare_runs(lr, hrs)
    got = [r["runs"][k]["distance"] for k in hrs]
    assert got == sorted(got) and got[0] > 0
    for (k, g), d in zip(zip(hrs, got), (0.002, 0.005, 0.008)):
        assert g == pytest.approx(slab_expected(d, T, s), rel=0.01), k
        assert r["runs"][k]["distance_series"]["value"] == pytest.approx([g] * 3)
    assert r["runs"]["d=0.002"]["match_velocity_error"] is None   # no match points


def test_disjoint_blobs_give_two(tmp_path):
    x = lattice([0.02, 0.02, 0.02], [0.06, 0.06, 0.06], 0.01)
    lr = write_run(tmp_path / "lr", steady(x, 0.0), 0.01)
    hr = write_run(tmp_path / "hr", steady(x + 0.12, 0.0), 0.01)
    assert compare_runs(lr, {"hr": hr})["runs"]["hr"]["distance"] == pytest.approx(2.0, abs=1e-6)


def test_resolution_independence(tmp_path):
    lo, hi = [0.04, 0.02, 0.04], [0.16, 0.14, 0.16]
    lr = write_run(tmp_path / "lr", steady(lattice(lo, hi, 0.01), 0.0), 0.01)
    runs = {f"s={s}": write_run(tmp_path / f"hr{s}", steady(lattice(lo, hi, s), 0.0), s)
            for s in (0.006, 0.005, 0.004)}
    r = compare_runs(lr, runs)
    for k in runs:
        assert r["runs"][k]["distance"] < 0.02, (k, r["runs"][k]["distance"])
    # a shift of half the LR spacing is far more than the resolution change
    shifted = write_run(tmp_path / "shift", steady(lattice(lo, hi, 0.005) + 0.005, 0.0), 0.005)
    assert compare_runs(lr, {"x": shifted})["runs"]["x"]["distance"] > 0.1


def test_cube_deposit_makes_a_box_the_same_at_every_spacing(tmp_path):
    """A box filled by lattices whose spacings divide it: every particle's cube tiles the box,
    so the fields are equal (distance 0 up to float32) with the default cube deposit; as points
    the lattices differ by their second moments near the faces."""
    lo, hi = [0.04, 0.02, 0.04], [0.16, 0.14, 0.16]
    lr = write_run(tmp_path / "lr", steady(lattice(lo, hi, 0.01), 0.0), 0.01)
    runs = {f"s={s}": write_run(tmp_path / f"hr{s}", steady(lattice(lo, hi, s), 0.0), s)
            for s in (0.006, 0.004, 0.02 / 3, 0.0075)}
    cube = compare_runs(lr, runs)
    point = compare_runs(lr, runs, deposit="point")
    assert cube["lr"]["deposit"] == "cube" and point["lr"]["deposit"] == "point"
    for k in runs:
        assert cube["runs"][k]["distance"] < 1e-5, (k, cube["runs"][k]["distance"])
        assert point["runs"][k]["distance"] > 0.003, (k, point["runs"][k]["distance"])


def test_cubes_reaching_through_a_wall_are_moved_inside(tmp_path):
    """The layer next to the wall at x = 0 settled to 0.3 s from it instead of 0.5 s: with
    walls="clip" (default) each of its cubes is moved back inside the tank, so the field is
    the lattice's own (distance 0); unclipped, the distance is that of the layer's smoothed
    profile shifted by 0.2 s (by quadrature)."""
    s = 0.01
    x = lattice([0.0, 0.0, 0.0], [0.2, 0.06, 0.2], s)      # the tank is [0, 0.2]^3
    settled = x.copy()
    settled[x[:, 0] < s, 0] -= 0.2 * s
    lr = write_run(tmp_path / "lr", steady(x, 0.0), s)
    hr = write_run(tmp_path / "hr", steady(settled, 0.0), s)
    clip = compare_runs(lr, {"hr": hr})
    none = compare_runs(lr, {"hr": hr}, walls="none")
    assert clip["lr"]["walls"] == "clip" and none["lr"]["walls"] == "none"
    assert clip["runs"]["hr"]["distance"] < 1e-6
    # unclipped: the layer's smoothed profile f(x) = Phi(x / sigma) - Phi((x - s) / sigma)
    # shifted by d = 0.2 s, over the fluid's depth; L1 per unit area computed by quadrature
    d, sigma = 0.2 * s, s
    xs = np.linspace(-6 * s, 7 * s, 20001)
    phi = np.vectorize(lambda u: 0.5 * (1 + math.erf(u / math.sqrt(2))))
    f = lambda u: phi(u / sigma) - phi((u - s) / sigma)   # noqa: E731
    l1 = np.abs(f(xs) - f(xs + d)).sum() * (xs[1] - xs[0])
    expected = l1 * (0.06 * 0.2) / (0.2 * 0.06 * 0.2)
    assert none["runs"]["hr"]["distance"] == pytest.approx(expected, rel=0.05)
    with pytest.raises(CommandError, match="walls"):
        compare_runs(lr, {"hr": hr}, walls="sometimes")


def test_distance_inside_the_match_points_sees_only_their_cells(tmp_path):
    """HR differs from the preview only by a blob far from every match point: the whole-tank
    distance sees it, the distance inside the match points is 0; a blob inside the first
    match point is seen by both, and by the region one as its share of the fluid there."""
    s = 0.01
    pool = lattice([0.0, 0.0, 0.0], [0.2, 0.08, 0.2], s)
    centre, radius = np.array([[0.06, 0.06, 0.06]]), 0.025
    lr = write_run(tmp_path / "lr", steady(pool, 0.0), s, points=(centre, radius))
    far = np.concatenate([pool, lattice([0.15, 0.15, 0.15], [0.19, 0.19, 0.19], s)])
    near = np.concatenate([pool, lattice([0.04, 0.09, 0.04], [0.08, 0.11, 0.08], s)])
    r = compare_runs(lr, {"far": write_run(tmp_path / "far", steady(far, 0.0), s),
                          "near": write_run(tmp_path / "near", steady(near, 0.0), s)})
    f, n = r["runs"]["far"], r["runs"]["near"]
    assert f["distance"] == pytest.approx(64 / 3200, rel=1e-4)   # the blob's volume, apart
    assert f["distance_in_match_points"] < 1e-6
    assert n["distance"] > 0.005 and n["distance_in_match_points"] > n["distance"]
    assert len(n["distance_in_match_points_series"]["value"]) == 3
    # by hand: the same sums over the cells within the sphere
    ref = compare.open_reference(lr)
    ns = min(ref.frames)
    mask = ref.grid.ball_mask(centre, [radius])
    cells = np.stack(np.meshgrid(*[ref.grid.lo[a] + ref.grid.cell * (np.arange(m) + 0.5)
                                   for a, m in enumerate(ref.grid.shape)], indexing="ij"), -1)
    assert torch.equal(mask, torch.as_tensor(((cells - centre[0]) ** 2).sum(-1) <= radius ** 2))
    pl, ph = ref.phi(ns).double(), ref.field(near, s ** 3).double()
    assert n["distance_in_match_points"] == pytest.approx(
        float((pl - ph).abs()[mask].sum() / pl[mask].sum()), rel=1e-4)   # frames are float32
    # a preview without match points: no region distance
    plain = write_run(tmp_path / "plain", steady(pool, 0.0), s)
    assert compare_runs(plain, {"far": tmp_path / "far"})["runs"]["far"][
        "distance_in_match_points"] is None


def test_cube_weights_conserve_volume_and_follow_the_overlap():
    """Hand-computed overlaps: a cube of 1.5 cells from u = 2.0 to 3.5 along x puts 2/3 of
    its volume in cell 2 and 1/3 in cell 3; weights always sum to one, also at the edge."""
    n = torch.tensor([10.0, 10.0, 10.0], dtype=torch.float64)
    u = torch.tensor([[2.75, 5.5, 5.5], [0.1, 9.9, 4.0]], dtype=torch.float64)
    idx, w = compare.OccupancyGrid._cube_weights(u, 1.5, n)
    assert torch.allclose(w.sum(1), torch.ones(2, dtype=torch.float64))
    x_share = {}
    for i, wi in zip(idx[0].tolist(), w[0].tolist()):
        x_share[i[0]] = x_share.get(i[0], 0.0) + wi
    x_share = {k: v for k, v in x_share.items() if v > 0}
    assert x_share == pytest.approx({2: 2 / 3, 3: 1 / 3})
    assert int(idx.min()) >= 0 and int(idx.max()) <= 9


def test_spacing_from_the_particles_without_a_graph(tmp_path):
    x = lattice([0.04, 0.02, 0.04], [0.16, 0.14, 0.16], 0.005)
    lr = write_run(tmp_path / "lr", steady(lattice([0.04, 0.02, 0.04], [0.16, 0.14, 0.16],
                                                   0.01), 0.0), 0.01)
    d = tmp_path / "nograph"
    d.mkdir()
    with McapOutput(d, {}) as out:
        pc = out.channel("/particles", "foxglove.PointCloud", POINTCLOUD_SCHEMA)
        for t in (0.0, 1 / FPS):
            pc.write(t, pointcloud_message(t, {"x": x[:, 0], "y": x[:, 1], "z": x[:, 2]}))
    r = compare_runs(lr, {"hr": d / "run.mcap"})["runs"]["hr"]
    assert r["spacing_source"] == "nearest-neighbour"
    assert r["spacing"] == pytest.approx(0.005, rel=1e-3)
    assert r["distance"] < 0.02 and r["common_frames"] == 2
    assert r["match_velocity_error"] is None


@pytest.mark.parametrize("keyframes_at_frames", [True, False])
def test_match_velocity_error_of_uniform_fields(tmp_path, keyframes_at_frames):
    x_lr = lattice([0.0, 0.0, 0.0], [0.2, 0.1, 0.2], 0.01)
    x_hr = lattice([0.0, 0.0, 0.0], [0.2, 0.1, 0.2], 0.005)
    ktimes = None if keyframes_at_frames else [0.005 + i / FPS for i in range(3)]
    lr = write_run(tmp_path / "lr", steady(x_lr, [1.0, 0.0, 0.0]), 0.01, points=POINTS,
                   keyframe_times=ktimes)
    hr = write_run(tmp_path / "hr", steady(x_hr, [1.0, 0.3, -0.4]), 0.005)
    r = compare_runs(lr, {"hr": hr})
    run = r["runs"]["hr"]
    assert run["match_velocity_error"] == pytest.approx(0.5, abs=1e-5)
    assert run["match_velocity_error_series"]["value"] == pytest.approx([0.5] * 3, abs=1e-5)
    # the first frame precedes every keyframe: sampled at the first keyframe's points
    assert run["match_source"] == ({"keyframe": 3, "sampled": 0} if keyframes_at_frames
                                   else {"keyframe": 0, "sampled": 3})
    assert run["match_samples"] == 9
    assert r["lr"]["match_points"] == 4
    assert r["self_check"]["match_velocity_error"] == pytest.approx(0.0, abs=1e-9)


def test_cli_bad_input_exits_2_with_one_line(tmp_path, capsys):
    x = lattice([0.02, 0.02, 0.02], [0.06, 0.06, 0.06], 0.01)
    lr = write_run(tmp_path / "lr", steady(x, 0.0), 0.01)
    corrupt = tmp_path / "corrupt.mcap"
    corrupt.write_bytes(b"\x89MCAP0\r\n" + bytes(range(256)) * 4)
    notmcap = tmp_path / "text.mcap"
    notmcap.write_text("hello")
    noparticles = write_run(tmp_path / "np", steady(x, 0.0), 0.01, particles=False)
    late = write_run(tmp_path / "late", [(5.0 + i / FPS, x, np.zeros_like(x)) for i in range(2)],
                     0.01)
    cases = [[str(lr), str(tmp_path / "missing.mcap")],
             [str(tmp_path / "missing.mcap"), str(lr)],
             [str(lr), str(corrupt)], [str(lr), str(notmcap)], [str(lr), str(noparticles)],
             [str(lr), str(late)], [str(lr), str(lr), "--label", "a", "b"],
             [str(lr), str(lr), "--side-by-side", str(tmp_path / "s.png"), "--times", "x"]]
    for argv in cases:
        assert main(["compare", *argv]) == 2, argv
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith("error: ") and "Traceback" not in err, \
            (argv, err)


def test_cli_prints_a_table_and_json(tmp_path, capsys):
    x = lattice([0.02, 0.02, 0.02], [0.1, 0.08, 0.1], 0.01)
    lr = write_run(tmp_path / "lr", steady(x, [0.0, -1.0, 0.0]), 0.01, points=POINTS)
    hr = write_run(tmp_path / "hr_standard", steady(x + [0.0, 0.003, 0.0], [0.0, -1.0, 0.2]),
                   0.01)
    assert main(["compare", str(lr), str(hr)]) == 0
    cap = capsys.readouterr()
    result = json.loads(cap.out)
    assert list(result["runs"]) == ["hr_standard"]      # default label: the run directory
    assert "hr_standard" in cap.err and "distance" in cap.err
    assert result["runs"]["hr_standard"]["match_velocity_error"] == pytest.approx(0.2, abs=1e-5)
    out_json, plot = tmp_path / "c.json", tmp_path / "d.png"
    assert main(["compare", str(lr), str(tmp_path / "hr_standard"), "--label", "HR standard",
                 "--json", str(out_json), "--plot", str(plot)]) == 0
    cap = capsys.readouterr()
    assert "HR standard" in cap.out and json.loads(out_json.read_text())["runs"]["HR standard"]
    assert plot.stat().st_size > 1000


def test_side_by_side_writes_the_expected_grid(tmp_path):
    from PIL import Image
    x = lattice([0.02, 0.02, 0.02], [0.18, 0.08, 0.18], 0.01)
    lr = write_run(tmp_path / "lr", steady(x, [0.0, -1.0, 0.0], n=4), 0.01, points=POINTS)
    hrs = {name: write_run(tmp_path / name, steady(lattice([0.02, 0.02, 0.02],
                                                           [0.18, 0.08, 0.18], 0.005),
                                                   [0.5, 0.0, 0.0], n=4), 0.005)
           for name in ("HR no control", "HR standard", "HR blended")}
    out = tmp_path / "sbs.png"
    info = side_by_side(lr, hrs, [0.0, 0.07, 0.1], out, view="front")
    img = Image.open(out)
    assert list(img.size) == info["size"]
    assert (info["rows"], info["cols"]) == (3, 4)
    pw, ph = info["panel"]
    assert info["size"] == [compare.LABEL_W + 4 * pw + compare.CBAR_W,
                            compare.TITLE_H + 3 * ph + compare.BOTTOM_H]
    assert tuple(info["size"]) == side_by_side_size(3, 4, ph / pw)
    assert info["times"] == pytest.approx([0.0, 2 / FPS, 3 / FPS], abs=1e-9)
    assert info["labels"] == ["LR preview", "HR no control", "HR standard", "HR blended"]
    rgb = np.asarray(img.convert("RGB"))
    red = (rgb[:, :, 0] > 200) & (rgb[:, :, 1] < 150) & (rgb[:, :, 2] < 120)
    assert red.sum() > 200   # match-point circles
    with pytest.raises(CommandError):
        side_by_side(lr, hrs, [7.0], out)


def test_many_match_points_are_drawn_behind_the_fluid_and_obstacles_as_wire_frames():
    from sphgraph.runtime.render import FEW_POINTS, sphere_style
    from sphgraph.runtime.compare.scene import StoredScene
    few, many = sphere_style(FEW_POINTS), sphere_style(10 * FEW_POINTS)
    assert few["zorder"] > 1 > many["zorder"]          # particles are drawn at zorder 1
    assert 0 < many["alpha"] < few["alpha"]
    from sphgraph import graphs
    graph = json.loads(Path(graphs.path("dam_break_obstacle")).read_text())
    # the SPHERIC Test 2 box obstacle, as the graph gives it
    (lo, hi), = StoredScene.read(graph).obstacles()
    assert lo == pytest.approx([0.6635, 0.0, 0.2985]) and hi == pytest.approx([0.8245, 0.161,
                                                                                0.7015])
    splash = json.loads(Path(graphs.path("splash")).read_text())
    assert StoredScene.read(splash).obstacles() == []
