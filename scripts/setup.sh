#!/usr/bin/env bash
# Creates the project's cached Python environment (libtorch via PyTorch, plus the Python
# packages the interop tests use). Idempotent: when the environment exists and matches
# scripts/requirements.txt it returns at once. Prints the environment's path.
#
#   REACT_CACHE_DIR   where the environment lives (default ~/.cache/react-rs)
set -euo pipefail
here=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
req="$here/requirements.txt"
cache=${REACT_CACHE_DIR:-${XDG_CACHE_HOME:-$HOME/.cache}/react-rs}
venv="$cache/venv-torch-2.13.0"
want=$(sha256sum "$req" | cut -c1-16)
stamp="$venv/.react-requirements-$want"

if [ -f "$stamp" ] && [ -x "$venv/bin/python" ]; then
  echo "$venv"
  exit 0
fi

mkdir -p "$cache"
# One set-up at a time (CI and a developer's shell may race on a shared cache).
exec 9>"$cache/.setup.lock"
flock 9
if [ ! -f "$stamp" ]; then
  echo "setup: creating $venv (torch is ~4.7 GB; a few minutes the first time)" >&2
  [ -x "$venv/bin/python" ] || python3 -m venv "$venv"
  "$venv/bin/python" -m pip install --quiet --disable-pip-version-check -r "$req" >&2
  rm -f "$venv"/.react-requirements-*
  touch "$stamp"
fi
echo "$venv"
