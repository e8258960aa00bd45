#!/usr/bin/env bash
# The main job. Until the learner lands this is the world's demo: it builds a small
# world, steps a teacher and a random walker through the batch environment, writes
# official result files and scores them. Extra arguments go to `r2r demo`.
set -euo pipefail
. "$(dirname "${BASH_SOURCE[0]}")/setup.sh" || exit 1
cd "$ENVDROP_ROOT"
cargo build --release --bins
exec target/release/r2r demo "$@"
