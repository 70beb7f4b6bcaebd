"""CUDA against CPU, then GPU throughput: the device half of docs/performance.md, in one short run.

    python bench/gpu_check.py                      # on a CUDA machine (bench/gpu_check.sh)
    python bench/gpu_check.py --device cpu --particles 20000 --steps 3   # dry run, any machine

1. Agreement: a small dam break (``--check-particles``, default 4000) is stepped on the CPU for
   ``--check-steps`` steps; at every step the same state is also evaluated on the device: the
   neighbour pairs within h must be identical (fluid-fluid and fluid-wall, Verlet skin on and
   off), densities and accelerations equal within float32 tolerance.
2. Throughput: the WCSPH dam break with about ``--particles`` (default 1M) particles at the fixed
   acoustic step, ``--warmup`` steps then ``--steps`` timed ones (synchronised), per-stage times,
   peak device memory per particle.

Prints one JSON line per result (and writes them to $OUT/gpu_check.jsonl when $OUT is set), with
the card's name. Exit 0 if every agreement check passed, 1 if one failed, 3 if the device is
missing. Imports only ``nodes`` (torch and pydantic), not the runtime: it runs wherever torch does.
"""
from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import platform
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

import torch  # noqa: E402

from sphgraph.nodes.boundary import BoxTank  # noqa: E402
from sphgraph.nodes.density import summation_density  # noqa: E402
from sphgraph.nodes.dfsph import PairGradients  # noqa: E402
from sphgraph.nodes.emitters import FluidBox  # noqa: E402
from sphgraph.nodes.eos import pressure_from_density  # noqa: E402
from sphgraph.nodes.forces import artificial_viscosity, pressure_acceleration  # noqa: E402
from sphgraph.nodes.integrators import SymplecticEuler  # noqa: E402
from sphgraph.nodes.neighbours import NeighbourSearch  # noqa: E402
from sphgraph.nodes.types import TimeStep  # noqa: E402

COLUMN = ((0.0, 0.0, 0.0), (0.1, 0.1, 0.05))
TANK = ((0.0, 0.0, 0.0), (0.6, 0.4, 0.05))
RESULTS: list[dict] = []


class Ctx:
    """The little of the run context the nodes used here need."""

    def __init__(self, device):
        self.device = torch.device(device)
        self.seed, self.next_stop, self.step, self.end_time = 0, math.inf, 0, math.inf
        self.phase = "step"

    def generator(self, node_id):
        return torch.Generator().manual_seed(0)

    def warn(self, node_id, message):
        print(f"warning: {node_id}: {message}", file=sys.stderr)

    def reserve(self, node_id, kind, count, param, spacing):
        """The run's size check (runtime.context.Context.reserve): none here, the sizes are
        the check's own."""


def emit(kind: str, **fields) -> None:
    row = {"check": kind, **fields}
    RESULTS.append(row)
    print(json.dumps(row), flush=True)
    out = os.environ.get("OUT")
    if out:
        with open(Path(out) / "gpu_check.jsonl", "a") as f:
            f.write(json.dumps(row) + "\n")


def sync(dev: torch.device) -> None:
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)


def scene(spacing: float, device: str):
    ctx = Ctx(device)
    p = FluidBox("column", FluidBox.Params(lo=COLUMN[0], hi=COLUMN[1], spacing=spacing)).run(ctx)
    p = p["particles"]
    b = BoxTank("tank", BoxTank.Params(lo=TANK[0], hi=TANK[1])).run(ctx, p)["boundary"]
    return ctx, p, b


def spacing_for(n: int) -> float:
    (x0, y0, z0), (x1, y1, z1) = COLUMN
    return ((x1 - x0) * (y1 - y0) * (z1 - z0) / n) ** (1.0 / 3.0)


def accelerations(p, nb, b):
    rho = summation_density(p, nb, b)
    pr = pressure_from_density(rho, p.rest_density, 20.0, "tait", 7.0, False)
    g = torch.tensor([0.0, -9.81, 0.0], device=p.x.device).expand(p.n, 3)
    a_np = g + artificial_viscosity(p, nb, b, rho, 1e-4, 0.0)
    return rho, a_np + pressure_acceleration(p, nb, b, rho, pr, accel=a_np)


def within(nb, x, xb):
    """Pairs of the list within h by the search's own float test, as sorted int64 keys."""
    def keys(xa, a, xs, s, m):
        d = xa[a] - xs[s]
        sq = d * d
        k = ((sq[:, 0] + sq[:, 1]) + sq[:, 2]) < nb.radius * nb.radius
        return torch.sort(a[k].cpu() * m + s[k].cpu()).values
    return keys(x, nb.i, x, nb.j, x.shape[0]), keys(x, nb.bi, xb, nb.bj, xb.shape[0])


def to_particles(p, dev):
    from dataclasses import replace
    return replace(p, x=p.x.to(dev), v=p.v.to(dev), ids=p.ids.to(dev))


def to(p, b, dev):
    from dataclasses import replace
    # a new Boundary: its cell index (Boundary.index) is built for dev at its first use
    return to_particles(p, dev), replace(b, x=b.x.to(dev), psi=b.psi.to(dev))


def rel_err(a, b) -> float:
    a, b = a.cpu().double(), b.cpu().double()
    return float((a - b).abs().max() / b.abs().max().clamp_min(1e-30)) if b.numel() else 0.0


def check_agreement(device: str, n: int, steps: int, skin: float, budget_s: float) -> bool:
    t_start = time.perf_counter()
    ctx, p, b = scene(spacing_for(n), "cpu")
    dctx = Ctx(device)
    _, bd = to(p, b, device)
    dt = 0.4 * p.spacing / 20.0
    cpu_nb = NeighbourSearch("nb", NeighbourSearch.Params(skin=skin))
    dev_nb = NeighbourSearch("nb", NeighbourSearch.Params(skin=skin))
    dev_plain = NeighbourSearch("nb", NeighbourSearch.Params(skin=0.0))
    cpu_nb.setup(ctx)
    for node in (dev_nb, dev_plain):
        node.setup(dctx)
    lists = {"cpu": None, "dev": None, "plain": None}   # the Verlet lists (graph state)
    integ = SymplecticEuler("integrate", SymplecticEuler.Params())
    worst = {"rho": 0.0, "accel": 0.0}
    ok, done = True, 0
    for step in range(steps):
        if time.perf_counter() - t_start > budget_s:
            break
        out = cpu_nb.run(ctx, p, b, lists["cpu"])
        nb, lists["cpu"] = out["neighbours"], out["verlet"]
        rho, a = accelerations(p, nb, b)
        pd = to_particles(p, device)
        out = dev_nb.run(dctx, pd, bd, lists["dev"])
        nbd, lists["dev"] = out["neighbours"], out["verlet"]
        out = dev_plain.run(dctx, pd, bd, lists["plain"])
        nbp, lists["plain"] = out["neighbours"], out["verlet"]
        rhod, ad = accelerations(pd, nbd, bd)
        want = within(nb, p.x, b.x)
        for name, got in (("skin", within(nbd, pd.x, bd.x)), ("plain", within(nbp, pd.x, bd.x))):
            for part, g, w in zip(("fluid", "wall"), got, want):
                if not torch.equal(g, w):
                    ok = False
                    emit("neighbours_mismatch", step=step, list=name, pairs=part,
                         device_pairs=int(g.numel()), cpu_pairs=int(w.numel()))
        worst["rho"] = max(worst["rho"], rel_err(rhod, rho))
        worst["accel"] = max(worst["accel"], rel_err(ad, a))
        p = integ.run(ctx, p, a, TimeStep(dt, "fixed_dt"), b)["particles"]
        done += 1
    tol = {"rho": 1e-5, "accel": 1e-4}
    ok = ok and all(worst[k] <= tol[k] for k in tol) and done > 0
    emit("agreement", device=device, particles=p.n, steps=done, skin=skin,
         max_rel_err_density=worst["rho"], max_rel_err_accel=worst["accel"],
         tolerance=tol, passed=ok,
         wall_s=round(time.perf_counter() - t_start, 2))
    return ok


def check_triton(device: str, n: int) -> bool:
    """The Triton kernels (nodes/triton_pairs.py) against the torch path on the device: the
    summation density, the pressure acceleration and DFSPH's continuity density rate of the
    check scene, relative error and time of each (fastest of 5).
    Skipped (reported) without CUDA or without Triton."""
    import importlib.util
    if torch.device(device).type != "cuda" or importlib.util.find_spec("triton") is None:
        emit("triton_density", device=device, skipped="needs CUDA and Triton (the extra triton)")
        return True
    ctx, p, b = scene(spacing_for(n), "cpu")
    dctx = Ctx(device)
    pd, bd = to(p, b, device)
    node = NeighbourSearch("nb", NeighbourSearch.Params(skin=0.0))
    node.setup(dctx)
    nb = node.run(dctx, pd, bd, None)["neighbours"]
    dev = torch.device(device)
    rho = summation_density(pd, nb, bd)
    pressure = 1e3 * (1.0 + pd.x[:, 1])
    grads = PairGradients(pd, nb, bd)
    velocity = torch.stack([torch.sin(7.0 * pd.x[:, 1]), pd.x[:, 0], -pd.x[:, 2]], dim=1)
    sums = {"density": lambda: summation_density(pd, nb, bd),
            "pressure": lambda: pressure_acceleration(pd, nb, bd, rho, pressure),
            "continuity": lambda: grads.density_rate(velocity)}
    ok = True
    for what, fn in sums.items():
        times, values = {}, {}
        for name, flag in (("torch", "0"), ("triton", "1")):
            os.environ["SPHGRAPH_TRITON"] = flag
            best = math.inf
            for _ in range(5):
                sync(dev)
                t = time.perf_counter()
                values[name] = fn()
                sync(dev)
                best = min(best, time.perf_counter() - t)
            times[name] = best
        os.environ["SPHGRAPH_TRITON"] = "0"
        err = rel_err(values["triton"], values["torch"])
        ok &= err <= 1e-5
        emit(f"triton_{what}", device=device,
             particles=pd.n, pairs=nb.pairs, max_rel_err=err, tolerance=1e-5,
             passed=err <= 1e-5, torch_ms=round(1e3 * times["torch"], 3),
             triton_ms=round(1e3 * times["triton"], 3))
    return ok


def throughput(device: str, n: int, steps: int, warmup: int, skin: float, budget_s: float):
    dev = torch.device(device)
    t0 = time.perf_counter()
    ctx, p, b = scene(spacing_for(n), device)
    dt = 0.4 * p.spacing / 20.0
    setup_s = time.perf_counter() - t0
    nbnode = NeighbourSearch("neighbours", NeighbourSearch.Params(skin=skin))
    nbnode.setup(ctx)
    verlet, searches0 = None, 0          # the Verlet list (graph state) and its builds
    integ = SymplecticEuler("integrate", SymplecticEuler.Params())
    if dev.type == "cuda":
        torch.cuda.reset_peak_memory_stats(dev)
        base = torch.cuda.memory_allocated(dev)
    stage = {"neighbours": 0.0, "forces": 0.0, "integrate": 0.0}
    timed, t_run = 0, None
    t_begin = time.perf_counter()
    for k in range(warmup + steps):
        if k == warmup:
            sync(dev)
            t_run = time.perf_counter()
            for s in stage:
                stage[s] = 0.0
            searches0 = verlet.builds if verlet is not None else 0
        if time.perf_counter() - t_begin > budget_s and k > warmup:
            break
        ta = time.perf_counter()
        out = nbnode.run(ctx, p, b, verlet)
        nb, verlet = out["neighbours"], out["verlet"]
        sync(dev)
        tb = time.perf_counter()
        _, a = accelerations(p, nb, b)
        sync(dev)
        tc = time.perf_counter()
        p = integ.run(ctx, p, a, TimeStep(dt, "fixed_dt"), b)["particles"]
        sync(dev)
        td = time.perf_counter()
        stage["neighbours"] += tb - ta
        stage["forces"] += tc - tb
        stage["integrate"] += td - tc
        if k >= warmup:
            timed += 1
    sync(dev)
    wall = time.perf_counter() - (t_run or time.perf_counter())
    row = {"device": device, "particles": p.n, "wall_samples": int(b.x.shape[0]),
           "steps": timed, "warmup": warmup, "dt": dt, "skin": skin,
           "searches": verlet.builds - searches0, "pairs": int(nb.i.numel()),
           "wall_pairs": int(nb.bi.numel()), "setup_s": round(setup_s, 2),
           "ms_per_step": 1e3 * wall / max(timed, 1),
           "particle_steps_per_s": p.n * timed / wall if wall > 0 and timed else None,
           "stage_ms_per_step": {s: 1e3 * v / max(timed, 1) for s, v in stage.items()},
           "finite": bool(p.x.isfinite().all() and p.v.isfinite().all())}
    if dev.type == "cuda":
        peak = torch.cuda.max_memory_allocated(dev)
        row.update(peak_memory_bytes=peak, bytes_per_particle=(peak - base) / p.n,
                   peak_bytes_per_particle_total=peak / p.n)
    emit("throughput", **row)
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="CUDA against CPU, then GPU throughput")
    ap.add_argument("--device", default="cuda", help="cuda (default) or cpu (dry run)")
    ap.add_argument("--particles", type=int, default=1_000_000, help="throughput size")
    ap.add_argument("--steps", type=int, default=20, help="timed throughput steps")
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--check-particles", type=int, default=4000)
    ap.add_argument("--check-steps", type=int, default=30)
    ap.add_argument("--skin", type=float, default=0.1, help="Verlet skin (fraction of h)")
    ap.add_argument("--budget", type=float, default=240.0,
                    help="seconds for everything (agreement gets a third)")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    dev = torch.device(args.device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        emit("device", error="CUDA not available to this torch", torch=torch.__version__)
        return 3
    info = {"device": str(dev), "torch": torch.__version__, "python": platform.python_version(),
            "date": datetime.date.today().isoformat(), "host": platform.node(),
            "cpu_threads": torch.get_num_threads()}
    if dev.type == "cuda":
        props = torch.cuda.get_device_properties(dev)
        info.update(gpu=torch.cuda.get_device_name(dev), gpu_memory_gib=round(
            props.total_memory / 2**30, 1), cuda=torch.version.cuda)
    else:
        info.update(gpu=None, note="dry run: device results compared with CPU on the CPU")
    emit("device", **info)
    ok = True
    for skin in sorted({args.skin, 0.0}, reverse=True):
        ok &= check_agreement(args.device, args.check_particles, args.check_steps, skin,
                              args.budget / 6)
    try:
        ok &= check_triton(args.device, args.check_particles)
    except Exception as e:   # a device check reports, it does not stop the throughput part
        ok = False
        emit("triton_density", device=args.device, error=f"{type(e).__name__}: {e}")
    left = args.budget - (time.perf_counter() - t0)
    try:
        throughput(args.device, args.particles, args.steps, args.warmup, args.skin,
                   max(left - 20.0, 10.0))
    except torch.cuda.OutOfMemoryError as e:
        emit("throughput", device=args.device, error=f"out of memory: {str(e).splitlines()[0]}")
    emit("summary", passed=ok, total_s=round(time.perf_counter() - t0, 1),
         gpu=info.get("gpu"))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
