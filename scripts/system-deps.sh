#!/usr/bin/env bash
# System packages the Python stack needs on a bare Debian 12 machine.
# Installs only what is missing; needs root (CI and developer machines are root).
set -euo pipefail
# The 2D model needs none. The 3D stack does: the gmsh wheel links libGLU/libGL/Xcursor/Xft/
# Xinerama/gomp (without them: "OSError: libGLU.so.1"), VTK renders off-screen through EGL with
# Mesa's llvmpipe (libegl1 libgl1-mesa-dri; without any GL library VTK segfaults).
TZ3D_SYSTEM_PACKAGES=${TZ3D_SYSTEM_PACKAGES:-libglu1-mesa libgl1 libxcursor1 libxft2 libxinerama1 libgomp1 libegl1 libgl1-mesa-dri}
# shellcheck disable=SC2086
bash "$(dirname "$0")/apt-missing.sh" system-deps $TZ3D_SYSTEM_PACKAGES
