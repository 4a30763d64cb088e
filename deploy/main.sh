#!/usr/bin/env bash
# Installs precontrol, then runs the main job on its default configuration: FrankaReach trained with PPO
# (one process, oracle state), with progress, a learning-curve PNG and a final evaluation table under runs/.
# Extra arguments go to the trainer (see: .venv/bin/precontrol-train --help).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
"$root/deploy/install.sh"
source "$root/deploy/env.sh"
venv="${PRECONTROL_VENV:-$root/.venv}"
cd "$root"
exec "$venv/bin/precontrol-train" "$@"
