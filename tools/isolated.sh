#!/usr/bin/env bash
# Run a command with DDS kept on this machine: in a private network namespace where only
# loopback exists, with ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST and a random ROS_DOMAIN_ID.
# Tests, demos and CI that start rclpy go through here; nothing they send can leave.
set -euo pipefail
(($#)) || { echo "usage: $0 COMMAND [ARG...]" >&2; exit 2; }

export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
export ROS_DOMAIN_ID="${ROS_DOMAIN_ID:-$((RANDOM % 100 + 1))}"

if [[ "${SLAM_PY_IN_NETNS:-}" == 1 ]]; then
  exec "$@"
fi
export SLAM_PY_IN_NETNS=1
if [[ "$(id -u)" == 0 ]]; then
  unshare_flags=(-n)
else
  unshare_flags=(-r -n)
fi
if ! unshare "${unshare_flags[@]}" true 2>/dev/null; then
  echo "isolated: cannot create a private network namespace (unshare ${unshare_flags[*]});" \
    "rclpy tests must not run on the host network. As root, or with user namespaces" \
    "enabled (sysctl kernel.unprivileged_userns_clone=1), it works." >&2
  exit 1
fi
exec unshare "${unshare_flags[@]}" bash -c 'ip link set lo up && exec "$@"' isolated "$@"
