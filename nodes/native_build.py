"""Building the C++ / OpenMP extensions of the CPU fast paths, once per machine.

An :class:`Extension` names a .cpp file shipped in the package; ``Extension.load()`` compiles
it with ``torch.utils.cpp_extension.load`` — a C++ compiler and ``ninja`` (a dependency of the
package) are needed — and caches the build in torch's extensions directory
(``$TORCH_EXTENSIONS_DIR``, default ``~/.cache/torch_extensions``, one folder per source digest):
later processes import the built module directly, in well under a second. A first build says
so on stderr, since it takes 30-60 s. A failure is kept as a one-line reason (``one_line``)
that the users of the extension report: the native neighbour search raises it, the native
pair kernels warn with it and fall back to torch.

This module depends on nothing else of sphgraph: the extensions are declared here as data
(:data:`NEIGHBOUR_SEARCH`, :data:`PAIR_KERNELS`, :data:`GUIDE_KERNELS`,
:data:`MATCH_KERNELS`, :data:`SOLID_KERNELS`, :data:`STATE_KERNELS`), and the modules that
use them import them. ``python -m sphgraph.nodes.native_build`` compiles them all now
(scripts/setup.sh runs it).
"""
from __future__ import annotations

import hashlib
import importlib.util
import os
import re
import shutil
import sys
import threading
from pathlib import Path
from typing import Callable

try:
    import fcntl
except ImportError:        # not POSIX: builds are not serialised between processes
    fcntl = None

# -ffp-contract=off: no fused multiply-adds, so the kernels round as the torch bodies do.
# -fno-math-errno -fno-trapping-math: sqrt sets no errno and no operation is taken to trap,
# so the compiler may vectorise the per-cell loops whose selects guard a division (the values
# are the same IEEE operations: nothing is reassociated).
CFLAGS = ["-O3", "-fopenmp", "-ffp-contract=off", "-fno-math-errno", "-fno-trapping-math",
          "-std=c++17"]
LDFLAGS = ["-fopenmp"]

_TELLING = re.compile(r"error:|not found|no such file|cannot|fatal|undefined", re.IGNORECASE)


def one_line(e: BaseException) -> str:
    """The gist of a build error in one line: its head plus the most telling line of the
    compiler output (torch's message starts with the whole command line)."""
    lines = [ln.strip() for ln in str(e).strip().splitlines() if ln.strip()]
    if not lines:
        return type(e).__name__
    head = lines[0] if len(lines) == 1 else lines[0].split(": [", 1)[0]
    telling = next((ln for ln in lines[1:] if _TELLING.search(ln)), None)
    text = f"{head}: {telling}" if telling else head
    return f"{type(e).__name__}: {text[:400]}"


def ensure_ninja_on_path() -> None:
    """torch's build runs ``ninja`` from PATH; the pip package puts it next to the interpreter,
    which is not on PATH when a virtual environment's python is run without activating it."""
    if shutil.which("ninja"):
        return
    dirs = [os.path.dirname(sys.executable)]
    try:
        import ninja  # the pip package
        dirs.insert(0, getattr(ninja, "BIN_DIR", ""))
    except ImportError:
        pass
    for d in dirs:
        if d and os.path.exists(os.path.join(d, "ninja")):
            os.environ["PATH"] = d + os.pathsep + os.environ.get("PATH", "")
            return


_LOCAL_INCLUDE = re.compile(r'^\s*#\s*include\s+"([^"]+)"', re.MULTILINE)


def source_files(source: Path) -> list[Path]:
    """``source`` and the headers of the package it includes by ``#include "name"`` (next to
    the file that includes them, recursively), each once, in the order first met: what a
    build is compiled from."""
    seen: list[Path] = []
    todo = [Path(source).resolve()]
    while todo:
        f = todo.pop(0)
        if f in seen:
            continue
        seen.append(f)
        for name in _LOCAL_INCLUDE.findall(f.read_text(errors="replace")):
            included = (f.parent / name).resolve()
            if not included.is_file():
                raise FileNotFoundError(f"{included} (included by {f.name}) is missing from "
                                        "the installed package")
            todo.append(included)
    return seen


def build_directory(name: str, source: Path) -> Path:
    """Where the build of ``name`` from ``source`` lives: a folder of torch's extensions root
    (``$TORCH_EXTENSIONS_DIR``, default ``~/.cache/torch_extensions``) named for the digest of
    the source and the headers it includes (:func:`source_files`), the flags and the torch and
    Python versions, so that two checkouts or versions never share (or rebuild) one build."""
    import torch
    first, *headers = source_files(Path(source))
    h = hashlib.sha256(first.read_bytes())
    for part in headers:
        h.update(part.name.encode() + b"\0" + part.read_bytes())
    h.update(repr((CFLAGS, LDFLAGS, torch.__version__, sys.version_info[:2])).encode())
    root = os.environ.get("TORCH_EXTENSIONS_DIR") or default_build_root()
    return Path(root) / f"{name}_{h.hexdigest()[:16]}"


def default_build_root() -> str:
    """torch's default extensions root, ``cpp_extension.get_default_build_root()``, computed
    as that function does without importing ``torch.utils.cpp_extension``: the import pulls
    in setuptools (0.03 s in a process that has prepared a graph, 0.11 s after a bare
    ``import torch``), which a process that only loads finished builds would pay inside its
    first run's step loop (the first native kernel loads its module). Falls back to the
    import if torch's cache-dir helper is not where it was (tests/test_native_search.py checks
    that the two agree)."""
    try:
        from torch._appdirs import user_cache_dir
    except ImportError:
        from torch.utils import cpp_extension
        return cpp_extension.get_default_build_root()
    return os.path.realpath(user_cache_dir(appname="torch_extensions"))


def _import(name: str, path: Path):
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def build_extension(name: str, source: Path, what: str):
    """The compiled module ``name`` from ``source``; raises with the reason when there is no
    compiler, no ninja, no source or a build error. ``what`` names it in the first-build message.

    A finished build is imported directly: no lock and no ninja, so a process killed at any
    moment never leaves anything that stops the next one. Only a missing build compiles, under
    an ``flock`` on the build folder (released by the kernel when its holder dies; torch's own
    ``lock`` file, which a killed builder leaves behind for ever, is removed first since the
    flock makes this process the only builder); the module file appears by an atomic rename,
    so a half-written one is never loaded."""
    if not Path(source).is_file():
        raise FileNotFoundError(f"{source} is missing from the installed package")
    folder = build_directory(name, source)
    built = folder / f"{name}.so"
    if built.is_file():
        return _import(name, built)
    from torch.utils import cpp_extension
    ensure_ninja_on_path()
    compiler = os.environ.get("CXX", "c++")
    if shutil.which(compiler) is None:
        raise RuntimeError(f"no C++ compiler: {compiler!r} is not on PATH (install g++ or set CXX)")
    if shutil.which("ninja") is None:
        raise RuntimeError("ninja is not installed (pip install ninja)")
    work = folder / "build"
    work.mkdir(parents=True, exist_ok=True)
    with open(folder / "flock", "w") as held:
        if fcntl is not None:
            fcntl.flock(held, fcntl.LOCK_EX)       # waits while another process builds
        if built.is_file():                        # it built while we waited
            return _import(name, built)
        (work / "lock").unlink(missing_ok=True)     # a killed builder's torch baton
        print(f"sphgraph: compiling the {what} (once per machine, about 30-60 s)",
              file=sys.stderr, flush=True)
        module = cpp_extension.load(name=name, sources=[str(source)], extra_cflags=list(CFLAGS),
                                    extra_ldflags=list(LDFLAGS), build_directory=str(work),
                                    verbose=False)
        os.replace(work / f"{name}.so", built)
        return module


class Extension:
    """One C++ extension of the package: compiled once per machine, loaded once per process.

    ``build`` (default: :func:`build_extension` of ``name``, ``source``, ``what``) is run by the
    first ``load()``; then ``module`` holds what it returned, or ``error`` the one-line reason
    it failed. Thread-safe."""

    def __init__(self, name: str, source: Path, what: str,
                 build: Callable[[], object] | None = None):
        self.name, self.source, self.what = name, Path(source), what
        self._build = build
        self._lock = threading.Lock()
        self.module = None
        self.error: str | None = None

    def build(self):
        """Compile (or load from the cache) now; raises with the reason."""
        if self._build is not None:
            return self._build()
        return build_extension(self.name, self.source, self.what)

    def load(self) -> bool:
        """Build once per process. True when this call recorded a new failure (the caller
        may say so, once)."""
        if self.module is not None or self.error is not None:
            return False
        with self._lock:
            if self.module is not None or self.error is not None:
                return False
            try:
                self.module = self.build()
            except Exception as e:          # missing compiler / ninja, compile error, ...
                self.error = one_line(e)
                return True
        return False

    def module_or_warn(self, instead: str):
        """The compiled module (built on first use), or None when it cannot be built: then one
        warning in one line, once per process, saying why and that ``instead`` runs."""
        if self.load():
            import warnings
            # line 0 of the .cpp: no source line printed under the warning
            warnings.warn_explicit(f"sphgraph: {self.what} unavailable, using {instead} "
                                   f"({self.error})", RuntimeWarning, str(self.source), 0,
                                   module=__name__)
        return self.module


_HERE = Path(__file__).parent
NEIGHBOUR_SEARCH = Extension("sphgraph_native_cell_list", _HERE / "search" / "native_cell_list.cpp",
                             "native neighbour search")
PAIR_KERNELS = Extension("sphgraph_native_pairs", _HERE / "native_pairs.cpp",
                         "native pair kernels")
GUIDE_KERNELS = Extension("sphgraph_native_guide", _HERE / "control" / "native_guide.cpp",
                          "native guide-grid kernels")
MATCH_KERNELS = Extension("sphgraph_native_match", _HERE / "control" / "native_match.cpp",
                          "native match-point kernels")
SOLID_KERNELS = Extension("sphgraph_native_solids", _HERE / "native_solids.cpp",
                          "native box-collision kernels")
STATE_KERNELS = Extension("sphgraph_native_state", _HERE / "native_state.cpp",
                          "native whole-state kernels")


EXTENSIONS = (NEIGHBOUR_SEARCH, PAIR_KERNELS, GUIDE_KERNELS, MATCH_KERNELS, SOLID_KERNELS,
              STATE_KERNELS)


def build_all(extensions: tuple[Extension, ...] = EXTENSIONS, workers: int | None = None,
              say: Callable[[str], None] = print) -> int:
    """Compile (or load from the cache) every native extension now, saying what is available:
    ``python -m sphgraph.nodes.native_build`` (scripts/setup.sh runs it, so that no run or test
    pays the first build). The builds run side by side, ``workers`` at once (default: one per
    core): each is one compiler process on one source file, so on two cores the five take
    about half the time they take one after another. Exit status 0 either way: the pure-torch
    paths serve without them."""
    import time
    from concurrent.futures import ThreadPoolExecutor, as_completed
    t0 = time.perf_counter()
    ensure_ninja_on_path()                  # once, before the threads (it may edit PATH)
    workers = workers or min(len(extensions), os.cpu_count() or 1)
    with ThreadPoolExecutor(max_workers=max(1, workers), thread_name_prefix="build") as pool:
        futures = {pool.submit(ext.load): ext for ext in extensions}
        for done in as_completed(futures):
            ext = futures[done]
            state = "ready" if ext.module is not None else f"unavailable ({ext.error})"
            say(f"{ext.what}: {state} ({time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(build_all())
