#!/usr/bin/env bash
# The seen/unseen gap of IL+RL on a synthetic world, the ablation's precondition:
#
#   bash scripts/gap.sh NAME [r2r synth flags...]
#
# generates runs/gap/NAME/world with `r2r synth --seed 0 FLAGS`, trains IL+RL for
# ITERS (300) iterations with seeds 0 and 1 side by side (one libtorch thread each, best/
# by val_unseen SR, as scripts/paper.sh does), evaluates each best/ on val_seen and
# val_unseen, and prints the greedy success rates and the gap.
set -euo pipefail
. "$(dirname "${BASH_SOURCE[0]}")/setup.sh" || exit 1
cd "$ENVDROP_ROOT"
[ "$#" -ge 1 ] || { echo "usage: bash scripts/gap.sh NAME [r2r synth flags...]" >&2; exit 2; }
name="$1"; shift
ITERS="${ITERS:-300}"
cargo build --release --bins
G="runs/gap/$name"
mkdir -p "$G/bin"
for b in r2r learner evaluator; do cp target/release/$b "$G/bin/$b"; done
B="$G/bin"
[ -f "$G/world/R2R_train.json" ] || "$B/r2r" synth --seed 0 "$@" --out "$G/world" >/dev/null
STORE="$G/world/features/default.r2rf"
pids=()
for seed in 0 1; do
  ( "$B/learner" --mode ilrl --iters "$ITERS" --data-dir "$G/world" --features "$STORE" --seed "$seed" \
      --threads 1 --eval-every 100 --select-split val_unseen --force --out "$G/s$seed" >"$G/s$seed.log" 2>&1 &&
    "$B/evaluator" run --checkpoint "$G/s$seed/best" --data-dir "$G/world" --features "$STORE" \
      --split val_seen --split val_unseen --threads 1 --json >"$G/s$seed.eval.json" ) &
  pids+=($!)
done
for p in "${pids[@]}"; do wait "$p"; done
python3 - "$G" "$name" <<'PY'
import json, sys
g, name = sys.argv[1], sys.argv[2]
gaps = []
for seed in (0, 1):
    d = json.load(open(f"{g}/s{seed}.eval.json"))
    seen, unseen = d["val_seen"]["sr"] * 100, d["val_unseen"]["sr"] * 100
    gaps.append(seen - unseen)
    print(f"{name} seed {seed}: val_seen SR {seen:.1f} %, val_unseen SR {unseen:.1f} %, gap {seen - unseen:+.1f}")
print(f"{name}: mean gap {sum(gaps) / len(gaps):+.1f} points")
PY
