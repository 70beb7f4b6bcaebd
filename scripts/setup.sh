#!/usr/bin/env bash
# Creates .venv and installs sphgraph into it.
# Usage: scripts/setup.sh [--cluster] [--export] [--studio] [--ray] [--triton] [--all]
#   --cluster  also builds torch-cluster from source (about 7 minutes on 2 cores) for its backend.
#   --export   also installs the extra `export` (plyfile, meshio, pysplashsurf: prebuilt wheels)
#              for sphgraph export / surface and the output.surface node.
#   --studio   also installs the studio (viser), Playwright's Python client and Debian's
#              chromium (apt-get, as root) for the studio's browser test; Playwright's own
#              browser download is never used.
#   --ray      also installs Ray (the extra `ray`, about 250 MB) for `sphgraph sweep`.
#   --triton   also installs Triton (the extra `triton`, about 290 MB): the Triton pair kernels
#              of the CUDA path, and their interpreter-mode tests.
#   --all      all of the above (what scripts/test.sh and CI use).
# torch 2.13.0 (CPU) goes in first, so nothing below can pull a multi-GB CUDA build.
set -euo pipefail
cd "$(dirname "$0")/.."
CLUSTER=0
STUDIO=0
EXTRAS="test"
for arg in "$@"; do
  case "$arg" in
    --cluster) CLUSTER=1 ;;
    --export) EXTRAS="$EXTRAS,export" ;;
    --studio) STUDIO=1; EXTRAS="$EXTRAS,studio,browser-test" ;;
    --ray) EXTRAS="$EXTRAS,ray" ;;
    --triton) EXTRAS="$EXTRAS,triton" ;;
    --all) CLUSTER=1; STUDIO=1; EXTRAS="$EXTRAS,export,studio,browser-test,ray,triton" ;;
    *) echo "setup.sh: unknown option $arg (expected --cluster, --export, --studio, --ray," \
            "--triton, --all)" >&2; exit 2 ;;
  esac
done
PY=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PY" -m venv .venv
PIP=".venv/bin/python -m pip"
# a download cut off mid-way (a 68 MB wheel failed so once, six tries in a row) is resumed and
# retried more than pip's defaults do; a pip too old for an option ignores its variable
export PIP_RETRIES="${PIP_RETRIES:-10}" PIP_RESUME_RETRIES="${PIP_RESUME_RETRIES:-20}"
export PIP_DEFAULT_TIMEOUT="${PIP_DEFAULT_TIMEOUT:-60}"
$PIP install -q --upgrade pip setuptools wheel
.venv/bin/python -c "import torch" 2>/dev/null || $PIP install -q torch==2.13.0
$PIP install -q -e ".[$EXTRAS]"
# compile the C++ fast paths now (once per machine, 2-3 minutes on 2 cores, the builds side by
# side; cached by torch), so that no run or test pays it; without a compiler the pure-torch
# paths serve, with a warning
.venv/bin/python -m sphgraph.nodes.native_build
if [ "$CLUSTER" = 1 ]; then
  if ! .venv/bin/python -c "import torch_cluster" 2>/dev/null; then
    echo "building torch-cluster from source (about 7 minutes on 2 cores)..."
    # no build isolation: build against the torch installed above, not a fresh download.
    # Its setup.py compiles its nine modules one after the other (no ninja); setuptools'
    # build_ext builds them side by side with `parallel`, set here through distutils' extra
    # config file (DIST_EXTRA_CONFIG), one job per core. And without debug information
    # (Python's own flags, then -g0): its link strips it anyway (-s), and writing it took a
    # third of the compile (docs/benchmarks.md, "The set-up's builds")
    cfg="$(mktemp)"
    printf '[build_ext]\nparallel = %s\n' "$(nproc 2>/dev/null || echo 2)" > "$cfg"
    flags="$(.venv/bin/python -c 'import sysconfig; print(sysconfig.get_config_var("CFLAGS") or "")') -g0"
    DIST_EXTRA_CONFIG="$cfg" CFLAGS="$flags" CXXFLAGS="$flags" \
      $PIP install -q --no-build-isolation "torch-cluster>=1.6"
    rm -f "$cfg"
  fi
fi
if [ "$STUDIO" = 1 ] && [ ! -x /usr/bin/chromium ]; then
  if [ "$(id -u)" = 0 ]; then
    echo "installing Debian's chromium for the studio's browser test..."
    apt-get update -q
    DEBIAN_FRONTEND=noninteractive apt-get install -y -q chromium
  else
    echo "setup.sh: not root, so chromium is not installed (run 'apt-get install chromium' as"\
         "root); the studio's browser test will be skipped" >&2
  fi
fi
