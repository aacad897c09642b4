# shellcheck shell=bash
# Source this file to work inside the project environment:
#   source scripts/env.sh
# - activates .venv (created by scripts/setup)
# - puts the venv prefix on AMENT_PREFIX_PATH (the ROS wheels install an
#   ament index into .venv/share, like a ROS install prefix)
# - keeps DDS discovery on this host unless you chose otherwise: an
#   ROS_AUTOMATIC_DISCOVERY_RANGE (and ROS_STATIC_PEERS) already set are kept, as
#   the launcher and the nodes do (boxpush_ros/nodes/discovery.py; docs/ROS.md,
#   "Across machines"). ROS_DOMAIN_ID is yours to set (default 0); `experiment`
#   leases a free one per team when it is unset.
_boxpush_root="$(cd "$(dirname "${BASH_SOURCE[0]:-$0}")/.." && pwd)"
export BOXPUSH_ROOT="$_boxpush_root"
export BOXPUSH_VENV="$_boxpush_root/.venv"

if [[ -f "$BOXPUSH_VENV/bin/activate" ]]; then
  # shellcheck disable=SC1091
  VIRTUAL_ENV_DISABLE_PROMPT=1 source "$BOXPUSH_VENV/bin/activate"
else
  echo "scripts/env.sh: warning: $BOXPUSH_VENV missing, run scripts/setup" >&2
fi

case ":${AMENT_PREFIX_PATH:-}:" in
  *":$BOXPUSH_VENV:"*) ;;
  *) export AMENT_PREFIX_PATH="$BOXPUSH_VENV${AMENT_PREFIX_PATH:+:$AMENT_PREFIX_PATH}" ;;
esac

if [[ -z "${ROS_AUTOMATIC_DISCOVERY_RANGE:-}" ]]; then
  export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
fi
unset _boxpush_root
