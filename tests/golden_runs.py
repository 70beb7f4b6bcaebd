"""Short runs of every shipped graph, hashed: the fingerprint of the engine's behaviour.

``tests/test_golden.py`` compares these with ``tests/data/golden.json``. A change meant to keep
behaviour (a refactor) must leave every hash unchanged; a change meant to alter the physics
rewrites the file on purpose, with the reason in its commit:

    python -m tests.golden_runs --write
"""
from __future__ import annotations

import hashlib
import json
import sys
import tempfile
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
GRAPHS = ROOT / "graphs"
GOLDEN = Path(__file__).with_name("data") / "golden.json"
UNTIL = 0.012        # simulated seconds: 10-40 steps of each WCSPH scene
UNTIL_INCOMPRESSIBLE = 0.05   # PCISPH and DFSPH take steps of 2-5 ms: 10-25 steps in this
PREVIEWS = {p.stem[: -len("_preview")]: p.name for p in GRAPHS.glob("*_preview.json")}
CONTROL_SUFFIXES = ("_controlled", "_blended", "_guided")


def platform_key() -> str:
    """What the bits depend on besides the code: torch's version and the CPU's vector ISA."""
    return f"torch {torch.__version__.split('+')[0]}, cpu {torch.backends.cpu.get_cpu_capability()}"


def state_hash(state) -> dict:
    """sha256 over every state variable's positions, velocities and ids, plus moments for a
    tolerance check on another platform."""
    h = hashlib.sha256()
    moments = {}
    for name in sorted(state):
        p = state[name]
        if not hasattr(p, "x"):
            continue
        for t in (p.x, p.v, p.ids):
            h.update(t.detach().cpu().contiguous().numpy().tobytes())
        x, v = p.x.double(), p.v.double()
        moments[name] = {"n": int(p.x.shape[0]), "time": float(p.time),
                         "x_mean": x.mean(0).tolist(), "v_mean": v.mean(0).tolist(),
                         "x_sq": float((x * x).sum()), "v_sq": float((v * v).sum())}
    return {"sha256": h.hexdigest(), "moments": moments}


def shipped_graphs() -> list[Path]:
    return sorted(GRAPHS.glob("*.json"))


def until_for(path: Path) -> float:
    """How long a graph runs here: long enough for some ten steps of its solver."""
    from sphgraph.graph.loader import load_graph        # noqa: PLC0415 (imported late)
    solver = load_graph(path).node("solver")
    return UNTIL if solver is None or solver.type == "solver.wcsph" else UNTIL_INCOMPRESSIBLE


def run_all(workdir: Path) -> dict:
    from sphgraph.runtime.session import run_graph      # noqa: PLC0415 (test helper, imported late)
    out: dict = {}
    keyframes = {}
    for scene, preview in PREVIEWS.items():
        d = workdir / f"{scene}_preview"
        run_graph(GRAPHS / preview, out=d, until=2 * until_for(GRAPHS / preview), progress=False)
        keyframes[scene] = d / "run.mcap"
    for path in shipped_graphs():
        sets = []
        spec = json.loads(path.read_text())
        for node in spec["nodes"]:
            if "keyframes" in node.get("params", {}):
                scene = path.stem
                for suffix in CONTROL_SUFFIXES:
                    scene = scene.split(suffix)[0]
                sets.append(f"{node['id']}.keyframes={keyframes[scene]}")
        until = until_for(path)
        res = run_graph(path, sets=sets, until=until, progress=False)
        out[path.name] = {"until": until, "steps": res.steps, **state_hash(res.state)}
    return out


def compute() -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        return {"platform": platform_key(), "graphs": run_all(Path(tmp))}


if __name__ == "__main__":
    result = compute()
    if "--write" in sys.argv:
        GOLDEN.parent.mkdir(exist_ok=True)
        GOLDEN.write_text(json.dumps(result, indent=1) + "\n")
        print(f"wrote {GOLDEN}")
    else:
        print(json.dumps(result, indent=1))
