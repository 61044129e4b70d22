#!/usr/bin/env bash
# openpi's own client (PyPI openpi-client, pinned in requirements.txt) against
# `d2vla serve`: creates a virtual environment (D2VLA_SERVE_VENV, default
# under /tmp), installs the pinned packages, builds the d2vla binary and runs
# tests/serve/openpi_client_test.py, the README's real-time chunking example
# (examples/rtc_robot_loop.py --check), then the fleet's failover through HAProxy
# (tests/serve/fleet_test.py; skipped with a note where haproxy is not
# installed — .ci/run installs it). Called by .ci/run.
set -euo pipefail
root="$(cd "$(dirname "$0")/../.." && pwd)"
cd "$root"
venv="${D2VLA_SERVE_VENV:-/tmp/d2vla-serve-venv}"
if [ ! -x "$venv/bin/python" ]; then
    python3 -m venv "$venv"
fi
"$venv/bin/pip" install --quiet --disable-pip-version-check -r tests/serve/requirements.txt
cargo build --quiet --bin d2vla
D2VLA_BIN="$root/target/debug/d2vla" "$venv/bin/python" tests/serve/openpi_client_test.py "$@"
# The README's real-time chunking example, checked: --rtc's switches jump less.
"$venv/bin/python" examples/rtc_robot_loop.py --spawn "$root/target/debug/d2vla" --check
if command -v haproxy >/dev/null 2>&1; then
    D2VLA_BIN="$root/target/debug/d2vla" "$venv/bin/python" tests/serve/fleet_test.py
else
    echo "fleet: skipped (haproxy is not installed: apt-get install haproxy)"
fi
