#!/usr/bin/env bash
# System packages the Python stack needs on a bare Debian 12 machine.
# Installs only what is missing; needs root (CI and developer machines are root).
set -euo pipefail
# The 2D model needs none; the packages below are for the 3D stack (gmsh, VTK off-screen).
TZ3D_SYSTEM_PACKAGES=${TZ3D_SYSTEM_PACKAGES:-}
missing=()
for p in $TZ3D_SYSTEM_PACKAGES; do
  dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  if [ "$(id -u)" != 0 ]; then
    echo "system-deps: missing ${missing[*]}; run as root or install them" >&2
    exit 1
  fi
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}"
fi
