#!/usr/bin/env bash
# Installs precontrol with its test dependencies, then checks the code (ruff lint and format, mypy; their
# settings are in pyproject.toml) and runs the whole test suite.
# Extra arguments go to pytest (e.g. deploy/test.sh -k ppo).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
"$root/deploy/install.sh"
source "$root/deploy/env.sh"
venv="${PRECONTROL_VENV:-$root/.venv}"
export ROS_LOG_DIR="${ROS_LOG_DIR:-$(mktemp -d /tmp/precontrol-roslog.XXXXXX)}"
export AMENT_PREFIX_PATH="$venv"
cd "$root"
echo "[test] ruff check, ruff format --check, mypy"
"$venv/bin/ruff" check --quiet .
"$venv/bin/ruff" format --check --quiet .
"$venv/bin/mypy"
# pytest exits 5 when it collects nothing: that is a failure here, as any non-zero code is.
# Two pytest-xdist workers, each with its own ROS domain (tests/conftest.py), a test file per worker at a time (its
# module fixtures are made once): the suite waits on node processes and DDS for about half its wall time.
# PRECONTROL_TEST_WORKERS=0 runs it in one process.
exec "$venv/bin/python" -m pytest -n "${PRECONTROL_TEST_WORKERS:-2}" --dist loadfile "$@"
