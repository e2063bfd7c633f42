#!/usr/bin/env bash
# Installs franka-sim (PyPI; a MuJoCo server speaking the FR3's network protocol) into a venv and
# compiles the mesh-free FR3 model it runs offline; prints the venv's path on the last line.
# Test tooling only: graspmolmo itself never needs Python. Idempotent (a finished venv is kept).
#   export GRASPMOLMO_FRANKA_SIM="$(bash tests/franka-sim/setup.sh | tail -n1)"
set -euo pipefail
VERSION=1.1.7
DIR="${GRASPMOLMO_FRANKA_SIM:-$HOME/.cache/graspmolmo/franka-sim-$VERSION}"
HERE="$(cd "$(dirname "$0")" && pwd)"
if [ ! -f "$DIR/.complete" ]; then
  rm -rf "$DIR"
  mkdir -p "$(dirname "$DIR")"
  if ! python3 -m venv "$DIR" >/dev/null 2>&1; then
    # Debian splits ensurepip out of python3.
    apt-get update -qq && apt-get install -y -qq python3-venv >/dev/null
    rm -rf "$DIR"
    python3 -m venv "$DIR"
  fi
  "$DIR/bin/python" -m pip install --quiet --disable-pip-version-check "franka-sim==$VERSION" >&2
  touch "$DIR/.complete"
fi
if [ ! -f "$DIR/fr3.xml" ] || [ "$HERE/build_mjcf.py" -nt "$DIR/fr3.xml" ]; then
  "$DIR/bin/python" "$HERE/build_mjcf.py" "$DIR/fr3.xml" >&2
fi
echo "$DIR"
