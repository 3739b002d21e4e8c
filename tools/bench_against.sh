#!/usr/bin/env bash
# Run a bench script for an older commit and for this working tree, alternately, under the
# shared bench lock, so that the two are timed in one session of the (shared, variable) VM:
#   tools/bench_against.sh REV bench/localization.py [ROUNDS]
# The older commit is exported with git archive into a temporary folder and run with this
# .venv (PYTHONPATH puts its slam_py first); each tree keeps its own numba cache.
set -euo pipefail
rev="$1"
script="$2"
rounds="${3:-2}"
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
old="$(mktemp -d)"
trap 'rm -rf "$old"' EXIT
git -C "$root" archive "$rev" | tar -x -C "$old"
body() {
  for ((i = 1; i <= rounds; i++)); do
    echo "== round $i: $rev"
    (cd "$old" && NUMBA_CACHE_DIR="$old/.cache" PYTHONPATH="$old" "$root/.venv/bin/python" "$script")
    echo "== round $i: working tree ($(git -C "$root" rev-parse --short HEAD))"
    (cd "$root" && NUMBA_CACHE_DIR="$root/.cache/numba" "$root/.venv/bin/python" "$script")
  done
}
lock="${BENCH_LOCK:-/work/bench.lock}"
if [[ -e "$lock" ]]; then
  exec 9>>"$lock"
  flock 9
fi
body
