#!/usr/bin/env bash
# The main job: trains the paper's follower (IL+RL) on the built-in synthetic world with
# in-process rollouts, shows progress, evaluates, checkpoints into runs/latest/.
# Without arguments a run already in runs/latest is continued (--resume); with
# arguments they all go to `learner` (see `target/release/learner --help`).
set -euo pipefail
. "$(dirname "${BASH_SOURCE[0]}")/setup.sh" || exit 1
cd "$ENVDROP_ROOT"
cargo build --release --bins
if [ "$#" -eq 0 ] && [ -f runs/latest/last/manifest.json ]; then
  exec target/release/learner --resume --out runs/latest
fi
exec target/release/learner "$@"
