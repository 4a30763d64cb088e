#!/usr/bin/env bash
# Installs precontrol, then runs the main job on its default configuration: FrankaReach learned from pixels
# (wrist camera -> the shipped frozen MAE encoder -> PPO) by the ROS 2 actor-learner graph: 2 sim nodes, one
# batching encoder node, 2 actor nodes, the learner node and the recorder, under deploy/supervisor.py.
# A bounded budget (deploy/configs/pixels_reach.json: 300k env steps), progress lines, a final deterministic
# evaluation, learning curve and metrics under runs/<time>-FrankaReach/.
# Extra arguments go to the supervisor, e.g. --set 'learner={"total_steps": 50000, "samples_per_update": 1024}'
# or --config deploy/configs/oracle_reach.json (see: python -m deploy.supervisor --help).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
"$root/deploy/install.sh"
source "$root/deploy/env.sh"
venv="${PRECONTROL_VENV:-$root/.venv}"
cd "$root"
exec "$venv/bin/python" -m deploy.supervisor --config deploy/configs/pixels_reach.json "$@"
