#!/usr/bin/env bash
# The paper's Table 3 ablation on the synthetic world, from one command:
#
#   bash scripts/paper.sh [--out DIR] [--seeds 0,1] [--features default|semantic]
#
# For each seed: IL, RL and IL+RL from scratch; the speaker; then from the IL+RL run's
# best/ checkpoint, back translation with no dropout, with feature dropout, with
# environmental dropout untied and tied (the paper's method), and pre-exploration (tied,
# on routes sampled in the unseen buildings). Every run's best/ is evaluated on val_seen
# and val_unseen; `learner ablation` writes DIR/ablation.md and DIR/ablation.png. Seeds
# run side by side, one libtorch thread each (two seeds fill this 2-core machine).
#
# The world: the synthetic world with 6 training buildings of 40 annotated routes each and
# a per-building style shift of 2.0 (the default world has 18 buildings of 80 routes and
# 0.5): few, distinct training environments seen many times over, so that IL+RL learns
# their look and the seen/unseen gap the paper's method addresses opens (README
# "Results": 11-12 points at this budget with style 2.0, 5 with 1.0, none with 240 routes
# per building).
#
# Running it again with the same --out keeps every row already evaluated and finishes the
# rest. Budgets (env overrides): IL_ITERS, RL_ITERS, ILRL_ITERS (300), SPEAKER_ITERS (600),
# SPEAKER_LR (5e-4: five times the paper's 1e-4, so that the speaker reads its routes within
# this budget), BT_ITERS (50), EVAL_EVERY (100).
set -euo pipefail
. "$(dirname "${BASH_SOURCE[0]}")/setup.sh" || exit 1
cd "$ENVDROP_ROOT"

OUT=runs/paper
SEEDS=0,1
FEATURES=default
while [ "$#" -gt 0 ]; do
  case "$1" in
    --out) OUT="$2"; shift 2 ;;
    --seeds) SEEDS="$2"; shift 2 ;;
    --features) FEATURES="$2"; shift 2 ;;
    *) echo "paper.sh: unknown argument $1 (expected --out DIR, --seeds a,b, --features default|semantic)" >&2; exit 2 ;;
  esac
done
ILRL_ITERS="${ILRL_ITERS:-300}"
IL_ITERS="${IL_ITERS:-$ILRL_ITERS}"
RL_ITERS="${RL_ITERS:-$ILRL_ITERS}"
SPEAKER_ITERS="${SPEAKER_ITERS:-600}"
SPEAKER_LR="${SPEAKER_LR:-5e-4}"
BT_ITERS="${BT_ITERS:-50}"
EVAL_EVERY="${EVAL_EVERY:-100}"

cargo build --release --bins
mkdir -p "$OUT/bin"
# The runs use a snapshot of the binaries, so a rebuild meanwhile changes nothing.
for b in r2r learner evaluator; do cp target/release/$b "$OUT/bin/$b"; done
BIN="$OUT/bin"
WORLD="$OUT/world"
if [ ! -f "$WORLD/R2R_train.json" ]; then
  "$BIN/r2r" synth --seed 0 --buildings 6 --train-routes 40 --val-seen-routes 24 --style 2.0 --out "$WORLD" >/dev/null
fi
if [ ! -f "$WORLD/R2R_explore.json" ]; then
  # Pre-exploration: routes in the unseen buildings, without instructions.
  "$BIN/r2r" routes --data-dir "$WORLD" --split val_unseen --per-scan 100 --seed 1 --out "$WORLD/R2R_explore.json" >/dev/null
fi
STORE="$WORLD/features/$FEATURES.r2rf"
[ -f "$STORE" ] || { echo "paper.sh: no feature store $STORE" >&2; exit 1; }

evaluate() { # run folder
  "$BIN/evaluator" run --checkpoint "$1/best" --data-dir "$WORLD" --features "$STORE" \
    --split val_seen --split val_unseen --threads 1 --json >"$1/eval.json.tmp"
  mv "$1/eval.json.tmp" "$1/eval.json"
}

# A row whose evaluation exists is kept: running the script again finishes what is missing.
row() { # run folder, learner args...
  local dir="$1"; shift
  [ -f "$dir/eval.json" ] && return 0
  "$BIN/learner" "$@" --out "$dir" && evaluate "$dir"
}

one_seed() {
  local seed="$1" dir="$OUT/seed$1"
  local common=(--data-dir "$WORLD" --features "$STORE" --seed "$seed" --threads 1 --eval-every "$EVAL_EVERY" --select-split val_unseen --force)
  mkdir -p "$dir"
  row "$dir/il" --mode il --iters "$IL_ITERS" "${common[@]}"
  row "$dir/rl" --mode rl --iters "$RL_ITERS" "${common[@]}"
  row "$dir/ilrl" --mode ilrl --iters "$ILRL_ITERS" "${common[@]}"
  if [ ! -f "$dir/speaker/bleu.json" ]; then
    "$BIN/learner" speaker --data-dir "$WORLD" --features "$STORE" --seed "$seed" --threads 1 \
      --iters "$SPEAKER_ITERS" --lr "$SPEAKER_LR" --eval-every "$SPEAKER_ITERS" --select-split val_seen --force \
      --out "$dir/speaker"
    "$BIN/evaluator" speak --checkpoint "$dir/speaker/best" --data-dir "$WORLD" --features "$STORE" \
      --split val_seen --split val_unseen --threads 1 --out "$dir/speaker" --json >"$dir/speaker/bleu.json.tmp"
    mv "$dir/speaker/bleu.json.tmp" "$dir/speaker/bleu.json"
  fi
  local bt=(--mode bt --init "$dir/ilrl/best" --speaker "$dir/speaker/best" --iters "$BT_ITERS")
  for kind in none feat untied tied; do
    row "$dir/bt-$kind" "${bt[@]}" --envdrop "$kind" "${common[@]}"
  done
  row "$dir/preexplore" "${bt[@]}" --envdrop tied --aug-split explore "${common[@]}"
}

started=$(date +%s)
pids=()
for seed in ${SEEDS//,/ }; do
  one_seed "$seed" >"$OUT/seed$seed.log" 2>&1 &
  pids+=($!)
done
status=0
for p in "${pids[@]}"; do wait "$p" || status=1; done
[ "$status" -eq 0 ] || { echo "paper.sh: a seed failed; see $OUT/seed*.log" >&2; exit 1; }
"$BIN/learner" ablation --dir "$OUT"
echo "paper.sh: $(( ($(date +%s) - started) / 60 )) min; $OUT/ablation.md, $OUT/ablation.png" >&2
