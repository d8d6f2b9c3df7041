#!/usr/bin/env bash
# Idempotent set-up: system packages, a virtual environment, Python packages and the C++
# extension. Each stage is skipped when what it provides is already there.
#
# Environment:
#   DIFFCLOTH_VENV         the virtual environment (default .venv)
#   DIFFCLOTH_CONSTRAINTS  the pip constraints file that pins every Python package the set-up
#                          installs (default constraints.txt, the versions the project is tested
#                          with); empty: the newest versions (make test-latest)
#   DIFFCLOTH_UPGRADE=1    upgrade the Python packages to the newest versions the constraints
#                          allow, every time (make test-latest)
set -euo pipefail
cd "$(dirname "$0")/.."

APT_PACKAGES="libeigen3-dev libsuitesparse-dev libopenblas-dev ninja-build cmake libgtest-dev"
# the package's dependencies and its test extra (pyproject.toml); versions from the constraints
PY_PACKAGES="numpy tqdm matplotlib imageio imageio-ffmpeg pytest pytest-xdist scipy osqp hypothesis gymnasium stable-baselines3 cma ray[rllib] ruff clang-format"
VENV="${DIFFCLOTH_VENV:-.venv}"
case "$VENV" in /*) ;; *) VENV="$PWD/$VENV" ;; esac
PY="$VENV/bin/python"
CONSTRAINTS="${DIFFCLOTH_CONSTRAINTS-constraints.txt}"
if [ -n "$CONSTRAINTS" ]; then
  if [ ! -f "$CONSTRAINTS" ]; then
    echo "[setup] the constraints file $CONSTRAINTS does not exist" >&2
    exit 1
  fi
  PIP_CONSTRAINTS=(-c "$PWD/$CONSTRAINTS")
else
  # the newest of everything but torch: 2.13.0 is the CPU build the project is built against
  # (a newer torch from PyPI is a CUDA build of several GB and needs another compiler standard)
  torch_only="$(mktemp)"
  trap 'rm -f "$torch_only"' EXIT
  echo "torch==2.13.0" > "$torch_only"
  PIP_CONSTRAINTS=(-c "$torch_only")
fi
UPGRADE=()
[ "${DIFFCLOTH_UPGRADE:-0}" = 1 ] && UPGRADE=(--upgrade --upgrade-strategy eager)

log() { echo "[setup] $*"; }
# Each stage that runs: `begin "what"` ... `done_stage`, which prints the stage's time.
stage_start=0
begin() { log "$*"; stage_start=$SECONDS; }
done_stage() { log "  done in $((SECONDS - stage_start)) s"; }

missing=""
for p in $APT_PACKAGES; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing="$missing $p"
done
if [ -n "$missing" ]; then
  begin "installing system packages:$missing"
  SUDO=""
  [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq $missing >/dev/null
  done_stage
fi

if [ ! -x "$PY" ]; then
  begin "creating $VENV"
  python3 -m venv "$VENV"
  done_stage
fi

if ! "$PY" -c "import torch, sys; sys.exit(0 if torch.__version__.startswith('2.13.0') else 1)" 2>/dev/null; then
  begin "installing torch==2.13.0"
  "$PY" -m pip install -q --upgrade "${PIP_CONSTRAINTS[@]}" pip setuptools wheel
  "$PY" -m pip install -q "${PIP_CONSTRAINTS[@]}" torch==2.13.0
  done_stage
fi

# The packages, and the constraints they were installed with: a change of either reinstalls.
stamp="$VENV/.py-packages"
want="$PY_PACKAGES | constraints: none"
[ -n "$CONSTRAINTS" ] && want="$PY_PACKAGES | constraints: $(sha256sum "$CONSTRAINTS" | cut -c1-16)"
if [ "${#UPGRADE[@]}" -gt 0 ] || [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  begin "installing Python packages${CONSTRAINTS:+ pinned by $CONSTRAINTS}: $PY_PACKAGES"
  set -f  # the names split into words, their brackets (extras) not read as patterns
  "$PY" -m pip install -q --no-build-isolation "${UPGRADE[@]}" "${PIP_CONSTRAINTS[@]}" $PY_PACKAGES
  set +f
  echo "$want" > "$stamp"
  done_stage
fi

# The extension is built in place (diffcloth/_C*.so, objects in build/, so a rebuild compiles
# only what changed and a wheel built later reuses them), only when a source or the build script
# is newer than the built module. The venv then gets an editable install of the package itself
# (metadata and the import hook only: DIFFCLOTH_SKIP_EXT=1), once.
mkdir -p build
so=$(ls diffcloth/_C*.so 2>/dev/null | head -n 1 || true)
need_build=1
if [ -n "$so" ]; then
  newer=$(find csrc setup.py pyproject.toml -newer "$so" -type f | head -n 1)
  [ -z "$newer" ] && need_build=0
fi
if [ "$need_build" = 1 ]; then
  begin "building the C++ extension in place (minutes the first time, on 2 cores; log in build/extension.log)"
  # ninja's "[k/N]" line of each compiled file as it goes; everything into the log
  set +e
  MAX_JOBS="${MAX_JOBS:-2}" "$PY" setup.py build_ext --inplace 2>&1 | tee build/extension.log |
    { grep --line-buffered -o '^\[[0-9]*/[0-9]*\] c++ .* -c [^ ]*' |
      sed -u 's| -MMD.* -c | |; s|^|[setup]   |'; true; }
  status=${PIPESTATUS[0]}
  set -e
  if [ "$status" -ne 0 ]; then
    tail -n 60 build/extension.log >&2
    echo "[setup] the extension did not build (full log: build/extension.log)" >&2
    exit 1
  fi
  done_stage
fi
here=$(cd / && "$PY" -c "import diffcloth, os; print(os.path.dirname(os.path.dirname(diffcloth.__file__)))" 2>/dev/null || true)
if [ "$here" != "$PWD" ]; then
  begin "installing the package into $VENV (editable)"
  if ! DIFFCLOTH_SKIP_EXT=1 "$PY" -m pip install -q --no-build-isolation --no-deps -e . \
      >build/install.log 2>&1; then
    cat build/install.log >&2
    exit 1
  fi
  done_stage
fi
(cd / && "$PY" -c "import diffcloth") || { echo "[setup] diffcloth does not import" >&2; exit 1; }

# The C++ unit tests (tests/cpp), rebuilt only when a source changed.
MAX_JOBS="${MAX_JOBS:-2}" bash scripts/build_cpp_tests.sh
