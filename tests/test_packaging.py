"""The installed package: one `sphgraph` namespace, the shipped graphs as package data, no
top-level `graph`/`nodes`/`runtime` in site-packages. Built as a wheel and installed into a
fresh virtual environment (its third-party dependencies seen through this environment's
site-packages, so nothing is downloaded), then run from a directory outside the source tree."""
import os
import site
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    build = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps",
                            "--no-build-isolation", "-w", str(out), str(ROOT)], check=True,
                           capture_output=True, text=True, cwd=out)
    (out / "build.log").write_text(build.stdout + build.stderr)
    (whl,) = out.glob("sphgraph-*.whl")
    return whl


def test_wheel_builds_without_setuptools_package_warnings(wheel):
    """Every folder that ships files is in the packages list (the data folders too), so the
    build says nothing of packages 'absent from the packages configuration'."""
    log = (wheel.parent / "build.log").read_text()
    assert "Successfully built sphgraph" in log
    assert "absent from the `packages` configuration" not in log, log


def test_wheel_holds_one_namespace_and_the_graphs(wheel):
    names = zipfile.ZipFile(wheel).namelist()
    tops = {n.split("/")[0] for n in names if not n.split("/")[0].endswith(".dist-info")}
    assert tops == {"sphgraph"}
    for must in ("sphgraph/__init__.py", "sphgraph/graph/validate.py",
                 "sphgraph/nodes/native_pairs.cpp", "sphgraph/nodes/search/native_cell_list.cpp",
                 "sphgraph/nodes/native_solids.cpp", "sphgraph/nodes/control/native_guide.cpp",
                 "sphgraph/nodes/control/guide_solve.h", "sphgraph/nodes/control/guide_common.h",
                 "sphgraph/runtime/cli.py", "sphgraph/runtime/sweep/task.py",
                 "sphgraph/graphs/dam_break.json",
                 "sphgraph/graphs/splash_preview.json", "sphgraph/graphs/meshes/bunny.ply",
                 "sphgraph/runtime/data/spheric_test2_water_heights.csv"):
        assert must in names, must


def test_installed_wheel_runs_from_any_directory(wheel, tmp_path):
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    py = venv / "bin" / "python"
    purelib = Path(subprocess.run([str(py), "-c", "import sysconfig; "
                                   "print(sysconfig.get_paths()['purelib'])"],
                                  capture_output=True, text=True, check=True).stdout.strip())
    subprocess.run([sys.executable, "-m", "pip", "--python", str(py), "install", "--no-deps",
                    "--no-index", "-q", str(wheel)], check=True, capture_output=True)
    # the dependencies (torch, mcap, ...) from this environment; a plain path line, so that
    # this environment's own .pth files (the editable sphgraph) are not processed
    deps = [p for p in site.getsitepackages() + [sysconfig.get_paths()["purelib"]]
            if Path(p).is_dir()]
    (purelib / "deps.pth").write_text("\n".join(dict.fromkeys(deps)) + "\n")
    work = tmp_path / "elsewhere"
    work.mkdir()
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    r = subprocess.run([str(venv / "bin" / "sphgraph"), "demo", "--list"], cwd=work, env=env,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "splash" in r.stdout and "ready" in r.stdout and "missing" not in r.stdout
    # the derived scenes find their bases (relative paths) inside the installed package, and
    # a user's file extends a shipped one by package name
    installed = purelib / "sphgraph" / "graphs" / "splash_blended.json"
    r = subprocess.run([str(venv / "bin" / "sphgraph"), "validate", str(installed)], cwd=work,
                       env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    (work / "mine.json").write_text('{"extends": "sphgraph.graphs:dam_break_pcisph.json", '
                                    '"nodes": [{"id": "res", "params": {"level": "medium"}}]}')
    r = subprocess.run([str(venv / "bin" / "sphgraph"), "plan", "mine.json", "--resolved"],
                       cwd=work, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert '"solver.pcisph"' in r.stdout and '"medium"' in r.stdout
    r = subprocess.run([str(py), "-c", "import sphgraph, sphgraph.runtime.session as s; "
                        "print(sphgraph.__file__); print(s.__file__); "
                        "print(sphgraph.graphs.path('dam_break'))"],
                       cwd=work, env=env, capture_output=True, text=True, check=True)
    for line in r.stdout.split():
        assert line.startswith(str(purelib)), line        # the wheel, not the source tree
    r = subprocess.run([str(py), "-c", "import nodes"], cwd=work, env=env, capture_output=True,
                       text=True)
    assert r.returncode != 0 and "No module named 'nodes'" in r.stderr
