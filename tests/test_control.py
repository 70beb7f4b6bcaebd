"""Match-point control (docs/control.md): placement, samples against analytic values, the
minimum-norm correction against a dense least-norm oracle, keyframes through MCAP, blending,
and the HR workflow end to end (bit-for-bit without match points, clear errors on bad files)."""
import copy
import json
import math
from dataclasses import replace

import pytest
import torch

from sphgraph.graph.loader import graph_from_dict
from sphgraph.nodes.control.correction import min_norm_correction
from sphgraph.nodes.control.keyframes import KEYFRAME_SCHEMA, track_from_messages
from sphgraph.nodes.control.matcher import blend_at, blend_goal, centroid_goal
from sphgraph.nodes.control.placement import MatchPointPlacement
from sphgraph.nodes.control.points import grid_centres, make_points
from sphgraph.nodes.control.sampling import point_pairs, sample, sample_points
from sphgraph.nodes.errors import NodeError
from sphgraph.runtime.cli import main
from sphgraph.runtime.mcap_read import RecoveryReport, recover_messages, scan_from
from sphgraph.runtime.session import default_registry, run_graph
from tests.helpers import ctx, fluid_box, resolved


def lattice(n=9, d=0.01, centre=(0.0, 0.0, 0.0)):
    a = (torch.arange(n, dtype=torch.float32) - (n - 1) / 2) * d
    g = torch.stack(torch.meshgrid(a, a, a, indexing="ij"), -1).reshape(-1, 3)
    return g + torch.tensor(centre)


def one_point(x=(0.0, 0.0, 0.0), radius=0.03, weight=1.0):
    return make_points([list(x)], radius, weight, "cpu")


# -- placement ------------------------------------------------------------------------------

def place(**params):
    node = MatchPointPlacement("place", MatchPointPlacement.Params(**params))
    p = fluid_box((0, 0, 0), (0.2, 0.1, 0.1), 0.01)
    return node.run(ctx(), p)["points"], p


def test_grid_points_do_not_overlap_and_stay_in_the_box():
    pts, _ = place(strategy="grid", lo=(0, 0, 0), hi=(0.2, 0.13, 0.1), radius=0.02)
    assert pts.k == 5 * 3 * 2
    d = torch.cdist(pts.x, pts.x) + torch.eye(pts.k) * 1e9
    assert float(d.min()) >= 2 * 0.02 - 1e-6          # touching at most, never overlapping
    assert bool((pts.x - pts.radius[:, None] >= -1e-6).all())
    assert bool((pts.x + pts.radius[:, None] <= torch.tensor([0.2, 0.13, 0.1]) + 1e-6).all())


def test_half_grid_covers_the_lower_half_of_the_fluid():
    pts, p = place(strategy="half_grid", radius=0.01)
    mid = 0.5 * float(p.x[:, 0].min() + p.x[:, 0].max())
    assert pts.k > 0 and float(pts.x[:, 0].max()) < mid
    assert torch.all(pts.radius == 0.01) and torch.all(pts.weight == 1.0)


def test_random_points_sit_on_particles_with_radii_in_range_and_are_seeded():
    a, p = place(strategy="random", count=20, r_min=0.01, r_max=0.03)
    b, _ = place(strategy="random", count=20, r_min=0.01, r_max=0.03)
    assert a.k == 20 and torch.equal(a.x, b.x) and torch.equal(a.radius, b.radius)
    assert bool((a.x[:, None, :] == p.x[None]).all(-1).any(1).all())   # exactly on particles
    assert float(a.radius.min()) >= 0.01 and float(a.radius.max()) <= 0.03
    assert len({tuple(r) for r in a.x.tolist()}) == 20     # distinct particles


def test_manual_points_and_file(tmp_path):
    pts, _ = place(strategy="points", points=[{"x": [0.1, 0.05, 0.05], "radius": 0.02,
                                               "weight": 0.5}])
    assert pts.k == 1 and float(pts.weight[0]) == 0.5
    f = tmp_path / "points.json"
    f.write_text(json.dumps({"match_points": pts.to_json()}))
    again, _ = place(strategy="file", file=str(f))
    assert torch.equal(again.x, pts.x) and torch.equal(again.weight, pts.weight)


@pytest.mark.parametrize("content, what", [
    ("{not json", "not valid JSON"),
    ('[{"x": [0, 0], "radius": 0.1}]', "[0].x"),
    ('[{"x": [0, 0, 0], "radius": -1}]', "[0].radius"),
    ('[{"x": [0, 0, 0], "radius": 1, "weight": 2}]', "[0].weight"),
])
def test_bad_match_point_file_is_a_clear_error(tmp_path, content, what):
    f = tmp_path / "bad.json"
    f.write_text(content)
    with pytest.raises(NodeError, match="node 'place' param 'file'") as e:
        place(strategy="file", file=str(f))
    assert what in str(e.value)


def test_grid_centres_pitch_is_two_radii():
    c = grid_centres((0, 0, 0), (0.1, 0.04, 0.04), 0.01)
    xs = sorted(set(round(v, 9) for v in c[:, 0].tolist()))
    assert len(xs) == 5 and all(abs(b - a - 0.02) < 1e-12 for a, b in zip(xs, xs[1:]))


# -- samples (eqs 10-13) --------------------------------------------------------------------

def test_uniform_velocity_samples_to_itself():
    x = lattice()
    v0 = torch.tensor([0.3, -1.2, 0.5])
    s = sample_points(one_point(), x, v0.expand_as(x))
    assert torch.allclose(s.d1[0].float(), v0, atol=1e-6)
    # D2 = v0 x (weighted mean offset) = 0 on a lattice symmetric about the point
    assert float(s.d2.abs().max()) < 1e-8 and not bool(s.sparse[0])


def test_rigid_rotation_gives_the_analytic_angular_sample():
    """v = w x r on an isotropic neighbourhood: D2 = -(2/3) w sum G |r|^2 / sum G."""
    x = lattice(n=11).double()
    w = torch.tensor([0.5, -2.0, 1.0], dtype=torch.float64)
    v = torch.linalg.cross(w.expand_as(x), x)
    pts = one_point(radius=0.045)    # no lattice point on the sphere's surface
    s = sample_points(pts, x.float(), v.float())
    r2 = (x * x).sum(-1)
    inside = r2 < 0.045 ** 2
    g = torch.exp(-r2[inside] / 0.0225 ** 2)
    expected = -(2.0 / 3.0) * w * float((g * r2[inside]).sum() / g.sum())
    assert torch.allclose(s.d2[0], expected, rtol=1e-4, atol=1e-9)
    assert float(s.d1.abs().max()) < 1e-6                       # no net translation


def test_gaussian_weighted_velocity_average():
    """D1 against a direct evaluation of eq 10 on random particles."""
    g = torch.Generator().manual_seed(1)
    x = torch.rand(500, 3, generator=g) * 0.1
    v = torch.randn(500, 3, generator=g)
    pts = make_points([[0.05, 0.05, 0.05]], 0.03, 1.0, "cpu")
    s = sample_points(pts, x, v)
    d = (x.double() - 0.05).norm(dim=-1)
    G = torch.where(d < 0.03, torch.exp(-d ** 2 / 0.015 ** 2), torch.zeros_like(d))
    ref = (G[:, None] * v.double()).sum(0) / G.sum()
    assert torch.allclose(s.d1[0], ref, atol=1e-9)


def test_sparsity_one_dominant_particle():
    x = torch.tensor([[0.0, 0.0, 0.0], [0.028, 0.0, 0.0], [0.0, -0.029, 0.0]])
    s = sample_points(one_point(), x, torch.ones_like(x))
    assert bool(s.sparse[0])           # max G / sum G ~ 0.97 > c2 = 0.4
    s_loose = sample_points(one_point(), x, torch.ones_like(x), c2=1.0)
    assert not bool(s_loose.sparse[0])


def test_sparsity_no_particle_in_range():
    x = torch.tensor([[1.0, 1.0, 1.0]])
    s = sample_points(one_point(), x, torch.ones_like(x))
    assert bool(s.sparse[0]) and int(s.count[0]) == 0 and float(s.d1.abs().max()) == 0.0


def test_sparsity_faint_particles_only():
    """All particles far out in the Gaussian tail: max G < c1."""
    x = torch.tensor([[0.0299, 0.0, 0.0], [-0.0299, 0.0, 0.0], [0.0, 0.0299, 0.0]])
    pts = make_points([[0.0, 0.0, 0.0]], 0.03, 1.0, "cpu", sigma_factor=0.1)
    s = sample_points(pts, x, torch.ones_like(x))
    assert float(s.max_g[0]) < 1e-5 and bool(s.sparse[0])


def test_full_neighbourhood_is_not_sparse():
    s = sample_points(one_point(), lattice(), torch.zeros(729, 3))
    assert not bool(s.sparse[0]) and float(s.max_g[0] / s.sum_g[0]) < 0.4


# -- the correction -------------------------------------------------------------------------

def correct(points, x, v, goal1, goal2, tol=1e-7, iters=50):
    pp = point_pairs(points.x, points.radius, points.sigma, x)
    s = sample(pp, v)
    w = points.weight.double()[:, None]
    res = min_norm_correction(pp, s.sum_g, w * (goal1 - s.d1), w * (goal2 - s.d2),
                              ~s.sparse, points.radius, tol, iters)
    return res, pp


def random_field(n, seed):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(n, 3, generator=g) * 0.1, torch.randn(n, 3, generator=g)


def test_one_isolated_point_matches_in_one_pass():
    x, v = random_field(4000, 2)
    pts = make_points([[0.05, 0.05, 0.05]], 0.02, 1.0, "cpu")
    goal1 = torch.tensor([[1.0, -2.0, 0.5]], dtype=torch.float64)
    goal2 = torch.tensor([[0.01, 0.0, -0.02]], dtype=torch.float64)
    res, _ = correct(pts, x, v, goal1, goal2, iters=1)
    assert res.iterations == 1 and res.converged
    s = sample_points(pts, x, v + res.dv.float())
    assert torch.allclose(s.d1, goal1, atol=1e-5)
    assert torch.allclose(s.d2, goal2, atol=1e-7)
    # without D2 to change on a neighbourhood symmetric about the point, the correction is the
    # the closed form for D1 (docs/control.md): dv = Delta1 G sum G / sum G^2
    xs = lattice()
    pl = one_point(radius=0.03)
    ppl = point_pairs(pl.x, pl.radius, pl.sigma, xs)
    sl = sample(ppl, torch.zeros(729, 3))
    delta = torch.tensor([[0.2, 0.1, -0.3]], dtype=torch.float64)
    rl = min_norm_correction(ppl, sl.sum_g, delta, torch.zeros_like(delta),
                             torch.tensor([True]), pl.radius, 1e-12, 1)
    closed = delta * (ppl.g * float(sl.sum_g[0]) / float((ppl.g ** 2).sum()))[:, None]
    assert rl.iterations == 1 and torch.allclose(rl.dv[ppl.p], closed, atol=1e-9)


def test_weight_scales_the_correction():
    x, v = random_field(3000, 3)
    pts = make_points([[0.05, 0.05, 0.05]], 0.02, 0.25, "cpu")
    s0 = sample_points(pts, x, v)
    goal1 = s0.d1 + torch.tensor([[1.0, 0.0, 0.0]], dtype=torch.float64)
    res, _ = correct(pts, x, v, goal1, s0.d2)
    s = sample_points(pts, x, v + res.dv.float())
    assert torch.allclose(s.d1, s0.d1 + torch.tensor([[0.25, 0.0, 0.0]],
                                                     dtype=torch.float64), atol=1e-5)


def test_overlapping_points_converge_to_the_dense_least_norm_solution():
    x, v = random_field(1500, 4)
    g = torch.Generator().manual_seed(5)
    pts = make_points((0.03 + 0.04 * torch.rand(6, 3, generator=g)).tolist(), 0.03, 1.0, "cpu")
    goal1 = torch.randn(6, 3, generator=g, dtype=torch.float64)
    goal2 = 0.01 * torch.randn(6, 3, generator=g, dtype=torch.float64)
    res, pp = correct(pts, x, v, goal1, goal2, tol=1e-8, iters=200)
    assert res.iterations > 1 and res.converged
    s = sample_points(pts, x, v + res.dv.float())
    assert torch.allclose(s.d1, goal1, atol=1e-4) and torch.allclose(s.d2, goal2, atol=1e-5)
    # oracle: the dense minimum-norm solution of the same 6K linear constraints
    n = x.shape[0]
    s0 = sample(pp, v)
    rows = torch.zeros(6 * 6, 3 * n, dtype=torch.float64)
    for q in range(pp.k.numel()):
        k, p, r, gk = int(pp.k[q]), int(pp.p[q]), pp.r[q], float(pp.g[q])
        for a in range(3):
            e = torch.zeros(3, dtype=torch.float64)
            e[a] = 1.0
            rows[6 * k + a, 3 * p + a] += gk
            rows[6 * k + 3: 6 * k + 6, 3 * p + a] += gk * torch.linalg.cross(e, r)
    rhs = (s0.sum_g[:, None] * torch.cat([goal1 - s0.d1, goal2 - s0.d2], -1)).reshape(-1)
    dense = (torch.linalg.pinv(rows) @ rhs).reshape(n, 3)
    assert torch.allclose(res.dv, dense, atol=1e-5 * float(dense.abs().max()))


def test_centroid_goal_asks_no_rotation_of_a_uniform_flow_sampled_one_sided():
    """The same uniform flow sampled in a full sphere (LR) and a half-empty one (HR, a free
    surface through the point): D2 differs only by D1 x centroid; the centroid goal matches
    HR's own D2, so the correction is a no-op, while the thesis's goal asks for a rotation."""
    v0 = torch.tensor([0.4, -1.0, 0.2])
    pts = one_point(radius=0.03)
    full = lattice()
    half = full[full[:, 1] < 0.0]
    lr = sample_points(pts, full, v0.expand_as(full))
    hr = sample_points(pts, half, v0.expand_as(half))
    assert float((hr.d2 - lr.d2).norm()) > 1e-3                 # the samples disagree
    goal2 = centroid_goal(lr.d1, lr.d2, lr.centroid, hr.centroid)
    assert torch.allclose(goal2, hr.d2, atol=1e-9)
    pp = point_pairs(pts.x, pts.radius, pts.sigma, half)
    res = min_norm_correction(pp, hr.sum_g, lr.d1 - hr.d1, goal2 - hr.d2,
                              torch.tensor([True]), pts.radius, 1e-7, 5)
    assert float(res.dv.abs().max()) < 1e-6


def test_sparse_and_zero_weight_points_are_left_alone():
    x, v = random_field(2000, 6)
    pts = make_points([[0.05, 0.05, 0.05], [5.0, 5.0, 5.0]], 0.02, [0.0, 1.0], "cpu")
    res, pp = correct(pts, x, v, torch.ones(2, 3, dtype=torch.float64),
                      torch.zeros(2, 3, dtype=torch.float64))
    assert float(res.dv.abs().max()) == 0.0 and res.iterations == 0


# -- keyframes ------------------------------------------------------------------------------

def small_preview(tmp_path, points, until=0.02, extra=None, name="lr"):
    g = resolved(ROOT_GRAPHS / "splash_preview.json")
    for n in g["nodes"]:
        if n["id"] == "place":
            n["params"] = {"strategy": "points", "points": points}
        if n["id"] == "record":
            n["params"]["rate"] = 0.0
        if extra and n["id"] in extra:
            n["params"].update(extra[n["id"]])
    out = tmp_path / name
    res = run_graph(graph_from_dict(g, "preview"), out=out, until=until, progress=False)
    return out / "run.mcap", res


from tests.conftest import ROOT  # noqa: E402

ROOT_GRAPHS = ROOT / "graphs"
IMPACT = [{"x": [0.1, 0.06, 0.1], "radius": 0.03, "weight": 1.0},
          {"x": [0.1, 0.17, 0.1], "radius": 0.03, "weight": 0.5}]


def test_keyframes_round_trip_through_mcap(tmp_path):
    path, res = small_preview(tmp_path, IMPACT)
    msgs = [(t, m) for _, t, m in recover_messages(path, "/keyframes")]
    assert len(msgs) == res.steps + 1                      # one per LR step, and the end state
    for _, m in msgs:
        assert set(KEYFRAME_SCHEMA["required"]) <= set(m)
    tr = track_from_messages(msgs)
    assert tr.k == 2 and tr.start == 0.0 and abs(tr.end - 0.02) < 1e-12
    assert torch.allclose(tr.x[0].float(), torch.tensor([p["x"] for p in IMPACT]))
    assert tr.weight.tolist() == [1.0, 0.5]
    # the drop falls at 1 m/s: the upper point sees it, the pool point sees still water
    assert abs(float(tr.d1[0, 1, 1]) + 1.0) < 0.05 and not bool(tr.sparse[0, 1])
    assert float(tr.d1[0, 0].norm()) < 1e-6
    # and the recorded samples are what the sampler gives on the logged particles
    from sphgraph.runtime.replay import open_log
    last = list(open_log(path).messages("/particles"))[0]
    f = last.fields
    xs = torch.tensor(last.positions)
    vs = torch.tensor(list(zip(f["vx"], f["vy"], f["vz"])))
    s = sample_points(tr.points_at(0, "cpu"), xs, vs)
    assert torch.allclose(s.d1, tr.d1[0], atol=1e-6)
    summary = open_log(path).summary
    assert summary["topics"]["/keyframes"]["schema"] == "sphgraph.control.Keyframe"
    assert summary["topics"]["/match_points"]["schema"] == "foxglove.SceneUpdate"


def synthetic_track(advect):
    msgs = []
    for k, t in enumerate([0.0, 0.01, 0.02]):
        msgs.append((t, {"time": t, "step": k, "count": 1, "x": [[0.1 + 0.01 * k * advect, 0, 0]],
                         "radius": [0.02], "weight": [1.0], "d1": [[float(k), 0.0, 0.0]],
                         "d2": [[0.0, float(10 * k), 0.0]], "sparse": [k == 1],
                         "advect": bool(advect)}))
    return track_from_messages(msgs)


@pytest.mark.parametrize("advect", [False, True])
def test_blending_gives_the_keyframe_values_at_alpha_0_and_1(advect):
    tr = synthetic_track(advect)
    c0, g1, g2, sp = blend_at(tr, 2, 0.0)
    assert torch.equal(c0, tr.x[2]) and torch.equal(g1, tr.d1[2]) and torch.equal(g2, tr.d2[2])
    c1, g1, g2, sp = blend_at(tr, 2, 1.0)
    assert torch.equal(g1, tr.d1[1]) and torch.equal(g2, tr.d2[1])
    expected = tr.x[2] - 0.01 * tr.d1[2] if advect else tr.x[2]
    assert torch.allclose(c1, expected)
    assert bool(sp[0])                                   # keyframe 1 is sparse
    k, alpha, *_ = blend_goal(tr, 0.0175)
    assert k == 2 and abs(alpha - 0.25) < 1e-9
    k, alpha, c, g1, *_ = blend_goal(tr, 0.02)
    assert k == 2 and alpha == 0.0 and torch.equal(g1, tr.d1[2])


# -- HR runs --------------------------------------------------------------------------------

def controlled_graph(kind, keyframes, points, level="low"):
    g = resolved(ROOT_GRAPHS / f"splash_{kind}.json")
    for n in g["nodes"]:
        if n["id"] == "place":
            n["params"] = {"strategy": "points", "points": points}
        if n["id"] == "match":
            n["params"]["keyframes"] = str(keyframes)
        if n["id"] == "res":
            n["params"]["level"] = level
    return g


def final(res):
    return res.state["fluid"]


def test_zero_match_points_give_the_uncontrolled_run_bit_for_bit(tmp_path):
    path, _ = small_preview(tmp_path, [])
    plain = resolved(ROOT_GRAPHS / "splash.json")
    ref = final(run_graph(graph_from_dict(plain, "plain"), until=0.02, progress=False))
    for kind in ("controlled", "blended"):
        g = controlled_graph(kind, path, [])
        res = run_graph(graph_from_dict(g, kind), until=0.02, progress=False)
        assert torch.equal(final(res).x, ref.x) and torch.equal(final(res).v, ref.v)


def test_hr_lands_on_keyframe_times_and_matches_them(tmp_path):
    path, lr = small_preview(tmp_path, IMPACT, until=0.01)
    g = controlled_graph("controlled", path, IMPACT, level="medium")
    out = tmp_path / "hr"
    res = run_graph(graph_from_dict(g, "hr"), out=out, until=0.01, progress=False)
    kf = [t for _, t, _ in recover_messages(path, "/keyframes")][1:]
    logged = [(t, m) for _, t, m in recover_messages(out / "run.mcap", "/control/residuals")]
    assert [t for t, _ in logged] == pytest.approx(kf, abs=1e-12)
    for _, m in logged:
        assert m["converged"] and m["d1_residual"] <= 1e-4 and m["active"] >= 1
    assert any(m["d1_error_before"] > 1e-3 for _, m in logged)   # HR really differed
    assert res.steps >= len(kf)


def test_blended_run_corrects_every_step(tmp_path):
    path, _ = small_preview(tmp_path, IMPACT, until=0.01)
    g = controlled_graph("blended", path, IMPACT, level="medium")
    out = tmp_path / "hr"
    res = run_graph(graph_from_dict(g, "hr"), out=out, until=0.01, progress=False)
    logged = [m for _, _, m in recover_messages(out / "run.mcap", "/control/residuals")]
    assert len(logged) == res.steps
    assert all(0.0 <= m["alpha"] <= 1.0 and m["d1_residual"] <= 1e-4 for m in logged)


def test_blend_relax_closes_the_fraction_of_the_gap_its_time_constant_gives(tmp_path):
    """relax = tau: one step of dt closes 1 - exp(-dt / tau) of the gap to the blended goal at
    an isolated point (the correction is linear in the goal); without the dt input it is an
    error naming the parameter."""
    from sphgraph.nodes.control.matcher import Blender
    from sphgraph.nodes.types import TimeStep
    from tests.helpers import ctx
    path, _ = small_preview(tmp_path, IMPACT[:1], until=0.01)
    node = Blender("match", Blender.Params(keyframes=str(path), relax=0.002,
                                           coverage="release"))
    node.setup(ctx())
    p = fluid_box((0.07, 0.03, 0.07), (0.13, 0.09, 0.13), 0.004)
    p = replace(p, time=float(node.track.times[3]), v=torch.full_like(p.x, 0.2))
    pts = node.track.points_at(3, "cpu")
    goal = node.track.d1[3]
    before = sample_points(pts, p.x, p.v).d1 - goal
    out = node.run(ctx(), p, dt=TimeStep(5e-4, "cfl"))["particles"]
    after = sample_points(pts, out.x, out.v).d1 - goal
    f = 1.0 - math.exp(-5e-4 / 0.002)
    assert torch.allclose(after, (1.0 - f) * before, rtol=1e-4, atol=1e-7)
    fresh = Blender("match", Blender.Params(keyframes=str(path), relax=0.002,
                                            coverage="release"))
    fresh.setup(ctx())
    with pytest.raises(NodeError, match="param 'relax'.*'dt' input"):
        fresh.run(ctx(), p)


def test_keyframes_of_another_scene_are_rejected(tmp_path, capsys):
    path, _ = small_preview(tmp_path, IMPACT)
    g = controlled_graph("controlled", path, IMPACT[:1])
    gf = tmp_path / "hr.json"
    gf.write_text(json.dumps(g))
    assert main(["run", str(gf), "--until", "0.01", "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "node 'match' param 'points'" in err[0] and "2 match points" in err[0]
    moved = copy.deepcopy(IMPACT)
    moved[0]["x"][0] += 0.01
    gf.write_text(json.dumps(controlled_graph("controlled", path, moved)))
    assert main(["run", str(gf), "--until", "0.01", "--quiet"]) == 2
    assert "differ" in capsys.readouterr().err


def test_missing_keyframe_file_is_a_clear_error(tmp_path, capsys):
    g = controlled_graph("controlled", tmp_path / "nope.mcap", IMPACT)
    gf = tmp_path / "hr.json"
    gf.write_text(json.dumps(g))
    assert main(["run", str(gf), "--until", "0.01", "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "param 'keyframes'" in err[0] and "no such file" in err[0]


def test_keyframes_that_end_early_are_an_error_or_released(tmp_path, capsys):
    path, _ = small_preview(tmp_path, IMPACT, until=0.01)
    g = controlled_graph("controlled", path, IMPACT)
    with pytest.raises(NodeError, match="cover t = 0 .. 0.01 s but this run ends at 0.02"):
        run_graph(graph_from_dict(copy.deepcopy(g), "hr"), until=0.02, progress=False)
    for n in g["nodes"]:
        if n["id"] == "match":
            n["params"]["coverage"] = "release"
    res = run_graph(graph_from_dict(g, "hr"), until=0.02, progress=False)
    assert res.time == pytest.approx(0.02)
    assert "released" in capsys.readouterr().err


def test_truncated_preview_is_used_up_to_its_last_complete_keyframe(tmp_path, capsys,
                                                                     monkeypatch):
    # small chunks, so that the file holds several whatever the wall clock did; cut inside the
    # chunk of the middle keyframe (the guide's attachments, written at once, make most of
    # the file's bytes: half the file need not hold half the keyframes)
    monkeypatch.setattr("sphgraph.runtime.mcap_output.CHUNK_SIZE", 2_048)
    path, _ = small_preview(tmp_path, IMPACT, until=0.03)
    monkeypatch.undo()
    cut = tmp_path / "cut.mcap"
    data = path.read_bytes()
    report = RecoveryReport(str(path), len(data))
    starts = [at for at, _, ch, _ in scan_from(path, report) if ch.topic == "/keyframes"]
    cut.write_bytes(data[: starts[len(starts) // 2] + 20])
    times = [t for _, t, _ in recover_messages(cut, "/keyframes")]
    assert 0 < len(times) and times[-1] < 0.03
    g = controlled_graph("controlled", cut, IMPACT)
    out = tmp_path / "hr"
    run_graph(graph_from_dict(g, "hr"), out=out, until=0.03, progress=False)
    assert "damaged preview" in capsys.readouterr().err
    logged = [t for _, t, _ in recover_messages(out / "run.mcap", "/control/residuals")]
    assert logged and max(logged) <= times[-1] + 1e-12


def test_advected_points_move_with_their_sampled_velocity(tmp_path):
    g = resolved(ROOT_GRAPHS / "splash_preview.json")
    for n in g["nodes"]:
        if n["id"] == "place":
            n["params"] = {"strategy": "points", "advect": True,
                           "points": [{"x": [0.1, 0.2, 0.1], "radius": 0.03}]}
        if n["id"] == "record":
            n["params"]["rate"] = 0.0
    g["edges"] = [e for e in g["edges"] if e["to"] != "record.points"] + [
        {"from": "state.points", "to": "record.points"}, {"from": "solver.dt", "to": "record.dt"}]
    g["state"]["points"] = {"init": "place.points", "next": "record.points"}
    out = tmp_path / "adv"
    run_graph(graph_from_dict(g, "adv"), out=out, until=0.02, progress=False)
    tr = track_from_messages([(t, m) for _, t, m in recover_messages(out / "run.mcap",
                                                                     "/keyframes")])
    assert tr.advect
    # x(t) = x(0) + integral of D1 dt (explicit Euler over the recorded steps)
    dt = tr.times[1:] - tr.times[:-1]
    expect = tr.x[0] + (dt[:, None, None] * tr.d1[:-1]).sum(0)
    assert torch.allclose(tr.x[-1], expect, atol=1e-6)
    assert float(tr.x[0, 0, 1] - tr.x[-1, 0, 1]) > 0.015          # the drop carried it down


def _sphere_frames(path):
    """(time, centres (K, 3)) of every /match_points frame of a run log."""
    return [(t, torch.tensor([[s["pose"]["position"][a] for a in "xyz"]
                              for s in m["entities"][0]["spheres"]], dtype=torch.float64))
            for _, t, m in recover_messages(path, "/match_points")]


def test_match_point_spheres_follow_advected_points_and_stay_with_fixed_ones(tmp_path):
    """The /match_points frames draw the points where they are at each frame: advected points
    at their keyframe positions of that time, fixed ones at their place every frame (the
    recorder keeps one list of spheres while the points do not change)."""
    g = resolved(ROOT_GRAPHS / "splash_preview.json")
    for n in g["nodes"]:
        if n["id"] == "place":
            n["params"] = {"strategy": "points", "advect": True,
                           "points": [{"x": [0.1, 0.2, 0.1], "radius": 0.03},
                                      {"x": [0.08, 0.05, 0.1], "radius": 0.02}]}
        if n["id"] == "record":
            n["params"].update(rate=0.0, fps=500.0)
    fixed = copy.deepcopy(g)
    g["edges"] = [e for e in g["edges"] if e["to"] != "record.points"] + [
        {"from": "state.points", "to": "record.points"}, {"from": "solver.dt", "to": "record.dt"}]
    g["state"]["points"] = {"init": "place.points", "next": "record.points"}
    run_graph(graph_from_dict(g, "adv"), out=tmp_path / "adv", until=0.02, progress=False)
    log = tmp_path / "adv" / "run.mcap"
    tr = track_from_messages([(t, m) for _, t, m in recover_messages(log, "/keyframes")])
    frames = _sphere_frames(log)
    assert len(frames) >= 5
    for t, centres in frames:
        k = int(torch.argmin((tr.times - t).abs()))
        assert abs(float(tr.times[k]) - t) < 1e-9
        assert torch.allclose(centres, tr.x[k].double(), atol=1e-6)
    assert float(frames[0][1][0, 1] - frames[-1][1][0, 1]) > 0.01      # it moved down
    for n in fixed["nodes"]:
        if n["id"] == "place":
            n["params"]["advect"] = False
    run_graph(graph_from_dict(fixed, "fixed"), out=tmp_path / "fixed", until=0.02,
              progress=False)
    frames = _sphere_frames(tmp_path / "fixed" / "run.mcap")
    want = torch.tensor([[0.1, 0.2, 0.1], [0.08, 0.05, 0.1]], dtype=torch.float64)
    assert len(frames) >= 5
    assert all(torch.allclose(c, want, atol=1e-6) for _, c in frames)


def test_advect_without_state_is_a_clear_error(tmp_path):
    g = resolved(ROOT_GRAPHS / "splash_preview.json")
    for n in g["nodes"]:
        if n["id"] == "place":
            n["params"]["advect"] = True
    g["edges"].append({"from": "solver.dt", "to": "record.dt"})
    with pytest.raises(NodeError, match="advect: true needs the match points as graph state"):
        run_graph(graph_from_dict(g, "adv"), until=0.01, progress=False)


PREVIEW_OWN = {"max_dt"}   # a preview may take its own steps (the obstacle's: its CFL limit)
PREVIEW_OWN_PROBES = {"land"}   # and sample its probes at them (the obstacle's: no landing)


def effective_params(node: dict) -> dict:
    """A node's parameters with every default filled in (what the run uses)."""
    return default_registry().get(node["type"]).Params(**node.get("params", {})).model_dump()


@pytest.mark.parametrize("scene", ["splash", "dam_break", "collision", "dam_break_obstacle"])
@pytest.mark.parametrize("kind", ["preview", "controlled", "blended", "guided"])
def test_control_graphs_add_only_control_to_their_plain_twin(scene, kind):
    base = resolved(ROOT_GRAPHS / f"{scene}.json")
    g = resolved(ROOT_GRAPHS / f"{scene}_{kind}.json")
    control = {"control.match_points", "control.record", "control.match", "control.blend",
               "control.guide"}
    extra = [n for n in g["nodes"] if n["id"] not in {m["id"] for m in base["nodes"]}]
    assert extra and all(n["type"] in control for n in extra)
    for n in base["nodes"]:
        (m,) = [m for m in g["nodes"] if m["id"] == n["id"]]
        assert m["type"] == n["type"]
        mine, theirs = effective_params(m), effective_params(n)
        if n["id"] == "res":
            mine["level"] = theirs["level"]
        if kind == "preview" and n["type"].startswith("solver."):
            mine.update({k: theirs[k] for k in PREVIEW_OWN})
        if kind == "preview" and n["type"].startswith("probe."):
            mine.update({k: theirs[k] for k in PREVIEW_OWN_PROBES})
        assert mine == theirs, f"{scene}_{kind}: node {n['id']}"
    assert all(e in g["edges"] for e in base["edges"])
    # the plain graphs pay nothing for control: no control node at all
    assert not any(n["type"] in control for n in base["nodes"])
    assert main(["validate", str(ROOT_GRAPHS / f"{scene}_{kind}.json")]) == 0


def test_gain_scales_every_point_weight_and_zero_turns_control_off(tmp_path):
    """``weight`` (the control gain) multiplies every m_i of eq 14: at 0.5 the first
    correction's goal error is exactly half that at 1 (the state before it is the same); at 0
    no point is active and the run is the uncontrolled one bit for bit."""
    path, _ = small_preview(tmp_path, IMPACT, until=0.002)
    first = {}
    for w in (1.0, 0.5, 0.0):
        g = controlled_graph("blended", path, IMPACT, level="medium")
        next(n for n in g["nodes"] if n["id"] == "match")["params"]["weight"] = w
        out = tmp_path / f"w{w}"
        res = run_graph(graph_from_dict(g, f"w{w}"), out=out, until=0.002, progress=False)
        logged = [m for _, _, m in recover_messages(out / "run.mcap", "/control/residuals")]
        first[w] = logged[0]
        if w == 0.0:
            assert all(m["active"] == 0 and m["max_dv"] == 0.0 for m in logged)
            plain = json.loads((ROOT_GRAPHS / "splash.json").read_text())
            next(n for n in plain["nodes"] if n["id"] == "res")["params"]["level"] = "medium"
            ref = final(run_graph(graph_from_dict(plain, "plain"), until=0.002, progress=False))
            assert torch.equal(final(res).x, ref.x) and torch.equal(final(res).v, ref.v)
    assert first[1.0]["d1_error_before"] > 0.0
    assert first[0.5]["d1_error_before"] == pytest.approx(0.5 * first[1.0]["d1_error_before"],
                                                          rel=1e-9)
    assert first[0.5]["active"] == first[1.0]["active"] >= 1


def test_the_points_alone_are_the_whole_tracks_points_and_times(tmp_path):
    """What guided matching reads of the keyframes: the first keyframe decoded, the later
    ones' times from the log (within a nanosecond of their own), no samples; the points of
    every keyframe the first's (static points), equal to the whole track's."""
    from sphgraph.nodes.control.keyframes import AdvectedPoints, points_track
    from sphgraph.runtime.context import Context
    from sphgraph.runtime.mcap_output import NullOutput
    path, _ = small_preview(tmp_path, IMPACT, until=0.02)
    ctx = Context(device=torch.device("cpu"), seed=0, output=NullOutput(), end_time=1.0)
    lean, _, damage = ctx.read_log(str(path), ["/keyframes"], None, ["/keyframes"])
    whole, _ = ctx.read_topics(str(path), ["/keyframes"])
    msgs = lean["/keyframes"]
    assert damage is None and len(msgs) > 3 and all(m is None for _, m in msgs[1:])
    assert msgs[0][1] == whole["/keyframes"][0][1]
    got, want = points_track(msgs), track_from_messages(whole["/keyframes"])
    assert torch.allclose(got.times, want.times, rtol=0, atol=1e-9) and got.times[0] == 0.0
    assert torch.equal(got.x, want.x) and torch.equal(got.radius, want.radius)
    assert torch.equal(got.weight, want.weight) and got.k == want.k and not got.advect
    assert got.d1 is None and got.sparse is None and got.centroid is None
    with pytest.raises(AdvectedPoints):
        points_track([(0.0, {**msgs[0][1], "advect": True})])
    with pytest.raises(ValueError, match="no keyframes"):
        points_track([])


def test_a_first_keyframe_that_is_not_an_object_is_a_value_error():
    from sphgraph.nodes.control.keyframes import AdvectedPoints, points_track
    with pytest.raises(ValueError, match="keyframe 0: malformed"):
        track_from_messages([(0.0, [1, 2])])
    with pytest.raises(AdvectedPoints):              # then read whole: the same ValueError
        points_track([(0.0, "x")])
