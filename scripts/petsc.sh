#!/usr/bin/env bash
# PETSc for the 3D model past one machine's direct solver (solid3d.linear_solver = "petsc"):
# Debian 12's PETSc 3.18 (OpenMPI, hypre, MUMPS, SuperLU_dist) and petsc4py built against it
# for the project's venv. Debian's own python3-petsc4py is built for /usr/bin/python3 and
# NumPy 1.24; the venv runs another Python with NumPy 2, so only the bindings are compiled
# here (about 40 s on this machine), not PETSc. Needs root for the packages, like
# system-deps.sh. Usage: scripts/petsc.sh [venv python]
set -euo pipefail
PY=${1:-.venv/bin/python}
PETSC_VERSION=3.18.5
PACKAGES="libpetsc-real3.18-dev openmpi-bin libopenblas0-pthread"  # OpenBLAS: MUMPS factorises 3.3x faster than on the reference BLAS
# shellcheck disable=SC2086
bash "$(dirname "$0")/apt-missing.sh" petsc $PACKAGES
if "$PY" -c "import petsc4py; assert petsc4py.__version__ == '$PETSC_VERSION'" 2>/dev/null; then
  exit 0
fi
# petsc4py 3.18's build hooks fail with today's setuptools (its rpath option handler takes a
# string, setuptools >= 70 passes a list), and its isolated build has no NumPy headers: so the
# wheel is built without isolation in a throw-away venv with an older setuptools, against the
# project venv's NumPy headers, and only the wheel goes into the project's venv
build=$(mktemp -d)
trap 'rm -rf "$build"' EXIT
"$PY" -m venv "$build/venv"
"$build/venv/bin/python" -m pip install --quiet "setuptools>=60,<70" wheel
numpy_include=$("$PY" -c 'import numpy; print(numpy.get_include())')
PETSC_DIR=/usr/lib/petscdir/petsc3.18/x86_64-linux-gnu-real PETSC_ARCH='' CFLAGS="-I$numpy_include -g0 -O1" \
  "$build/venv/bin/python" -m pip wheel --quiet --no-build-isolation --no-deps "petsc4py==$PETSC_VERSION" -w "$build/wheels"
"$PY" -m pip install --quiet --no-deps "$build"/wheels/petsc4py-*.whl
"$PY" -c "import petsc4py; petsc4py.init([]); from petsc4py import PETSc; print('petsc4py', petsc4py.__version__, 'with PETSc', '.'.join(map(str, PETSc.Sys.getVersion())))"
