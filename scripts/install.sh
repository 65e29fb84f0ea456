#!/usr/bin/env bash
# Installs MLA-JAX and what it needs: Debian packages (open3d loads libusb and libgomp; libgl1
# for its rendering module) and the Python package with the given extras (e.g. "test").
set -euo pipefail
cd "$(dirname "$0")/.."
export DEBIAN_FRONTEND=noninteractive
extras="${1:-}"

missing=()
for pkg in libusb-1.0-0 libgomp1 libgl1; do
  dpkg -s "$pkg" >/dev/null 2>&1 || missing+=("$pkg")
done
if [ "${#missing[@]}" -gt 0 ]; then
  apt-get update -qq
  apt-get install -y -qq "${missing[@]}"
fi

if [ -n "$extras" ]; then
  python -m pip install -q -e ".[${extras}]"
else
  python -m pip install -q -e .
fi

# The tests check our policy server against openpi's own client, which pins numpy < 2: it lives in
# a virtual environment of its own (MLA_JAX_OPENPI_VENV), made once.
if [ "$extras" = "test" ]; then
  venv="${MLA_JAX_OPENPI_VENV:-$HOME/.cache/mla_jax/openpi-client-venv}"
  if [ ! -x "$venv/bin/python" ] || ! "$venv/bin/python" -c "import openpi_client.websocket_client_policy" 2>/dev/null; then
    python -m venv "$venv"
    # (0.1.2 imports typing_extensions without declaring it)
    "$venv/bin/python" -m pip install -q "openpi-client==0.1.2" typing_extensions
  fi
fi
