#!/usr/bin/env bash
# The real-data table from one command (issue 19): semantic views of the real training
# buildings, IL+RL with each feature set, the speaker, and the back-translation ablation.
#
#   bash scripts/real.sh [--out DIR] [--minutes M] [--data-dir D] [--stages features,ilrl,speaker,ablation]
#
# Data: D (default ../shared/data or $ENVDROP_SHARED/data), trained on devtrain, selected
# on devunseen (the 6 held-out buildings), reported on devval_seen and devunseen.
#
# 1. features: geometry (16 numbers per view), objects (REVERIE's boxes, the share of the
#    view each mpcat40 class covers, square-rooted), objects-raw (names seen 50 times in
#    devtrain, then mpcat40), captions (NavGPT's BLIP-2 captions, 512 words of devtrain's
#    captions); each semantic store is concatenated after geometry, whose channels are kept
#    (never dropped by environmental or feature dropout).
# 2. ilrl: IL+RL from scratch on each store for M minutes (two at a time, one libtorch
#    thread each: this 2-core machine is full), then `learner compare` → DIR/ilrl.md|png.
# 3. speaker: on the store of the best IL+RL run, the speaker for SPEAKER_ITERS iterations;
#    greedy BLEU-4 on devval_seen and devunseen (`evaluator speak`) → DIR/speaker/bleu.json.
# 4. ablation: from the best IL+RL run's best/ checkpoint, M minutes each: IL+RL continued,
#    BT (no dropout), BT + feature dropout, BT + env drop untied, BT + env drop tied, and
#    pre-exploration (tied, routes sampled in devunseen, instructions by the speaker)
#    → DIR/ablation.md|png. ABLATION_ARMS picks arms (default: all six).
#
# docs/results/real.md is written from DIR at the end (with the commands). A stage whose
# outputs exist is skipped: running again with the same --out finishes what is missing.
#
# Environment: SEED (the runs' seed, default 0; IL+RL continued takes it with --resume --seed, so
# a second seed of the ablation forks the same start), ILRL_ARMS (stores of the ilrl stage, default
# all five), BEST (the store the speaker and the ablation use, default the best IL+RL run's),
# SPEAKER_ITERS (1500), SPEAKER_THREADS (2), ABLATION_ARMS, EVAL_EVERY (200), PARALLEL (runs
# at a time, 2), REPORT (the page's name under docs/results/, default real), ILRL_LR (the
# learning rate of the ilrl stage's runs, default 1e-4, the paper's; every ablation arm trains at
# the rate of the run it starts from, its checkpoint's).
set -euo pipefail
. "$(dirname "${BASH_SOURCE[0]}")/setup.sh" || exit 1
cd "$ENVDROP_ROOT"

OUT=runs/real
MINUTES=60
DATA="${ENVDROP_SHARED:-$ENVDROP_ROOT/../shared}/data"
STAGES=features,ilrl,speaker,ablation
while [ "$#" -gt 0 ]; do
  case "$1" in
    --out) OUT="$2"; shift 2 ;;
    --minutes) MINUTES="$2"; shift 2 ;;
    --data-dir) DATA="$2"; shift 2 ;;
    --stages) STAGES="$2"; shift 2 ;;
    *) echo "real.sh: unknown argument $1 (expected --out DIR, --minutes M, --data-dir D, --stages a,b)" >&2; exit 2 ;;
  esac
done
[ -d "$DATA/connectivity" ] || { echo "real.sh: $DATA has no connectivity/ (give --data-dir)" >&2; exit 1; }
SEM="$DATA/semantics"
# The settings given in the environment, written into the report's command line.
GIVEN=""
for v in SEED ILRL_ARMS ILRL_LR BEST SPEAKER_ITERS SPEAKER_THREADS ABLATION_ARMS EVAL_EVERY PARALLEL REPORT; do
  [ -n "${!v+x}" ] && GIVEN+="$v=${!v} "
done
SPEAKER_ITERS="${SPEAKER_ITERS:-1500}"
SPEAKER_THREADS="${SPEAKER_THREADS:-2}"
SEED="${SEED:-0}"
PARALLEL="${PARALLEL:-2}"
REPORT="${REPORT:-real}"
ABLATION_ARMS="${ABLATION_ARMS:-ilrl,bt-none,bt-feat,bt-untied,bt-tied,preexplore}"
EVAL_EVERY="${EVAL_EVERY:-200}"
ILRL_LR="${ILRL_LR:-1e-4}"
has() { [[ ",$STAGES," == *",$1,"* ]]; }

cargo build --release --bins
mkdir -p "$OUT/bin" "$OUT/features"
# Replaced by a rename, so that a real.sh already running from the same DIR keeps its copy.
for b in r2r learner evaluator; do cp target/release/$b "$OUT/bin/$b.new" && mv -f "$OUT/bin/$b.new" "$OUT/bin/$b"; done
BIN="$OUT/bin"
F="$OUT/features"
COMMON=(--data-dir "$DATA" --train-split devtrain --eval-splits devval_seen,devunseen --select-split devunseen --threads 1 --eval-every "$EVAL_EVERY" --seed "$SEED")
SPLITS=(--splits devval_seen,devunseen --select devunseen)

if has features; then
  started=$SECONDS
  [ -f "$F/geometry.r2rf" ] || "$BIN/r2r" features geometry --data-dir "$DATA" --output "$F/geometry.r2rf"
  [ -f "$F/objects40.r2rf" ] || "$BIN/r2r" features objects --data-dir "$DATA" --bbox "$SEM/reverie_bbox" \
    --mapping "$SEM/category_mapping.tsv" --transform sqrt --output "$F/objects40.r2rf"
  [ -f "$F/objects-raw.r2rf" ] || "$BIN/r2r" features objects --data-dir "$DATA" --bbox "$SEM/reverie_bbox" \
    --mapping "$SEM/category_mapping.tsv" --transform sqrt --classes raw --min-count 50 --train-split devtrain \
    --output "$F/objects-raw.r2rf"
  [ -f "$F/captions512.r2rf" ] || "$BIN/r2r" features captions --data-dir "$DATA" \
    --observations "$SEM/navgpt/observations_list" --vocab-size 512 --train-split devtrain --output "$F/captions512.r2rf"
  cat_store() { # output, inputs...
    local out="$1"; shift
    local args=()
    for i in "$@"; do args+=(--input "$i"); done
    [ -f "$out" ] || "$BIN/r2r" features concat "${args[@]}" --envdrop-keep geometry --output "$out"
  }
  cat_store "$F/geo+objects.r2rf" "$F/geometry.r2rf" "$F/objects40.r2rf"
  cat_store "$F/geo+objects-raw.r2rf" "$F/geometry.r2rf" "$F/objects-raw.r2rf"
  cat_store "$F/geo+captions.r2rf" "$F/geometry.r2rf" "$F/captions512.r2rf"
  cat_store "$F/geo+objects+captions.r2rf" "$F/geometry.r2rf" "$F/objects40.r2rf" "$F/captions512.r2rf"
  echo "real.sh: features in $((SECONDS - started)) s" >&2
fi

# The iteration a checkpoint folder holds (the first "iteration" of its manifest).
iteration_of() { sed -n 's/.*"iteration": *\([0-9]*\).*/\1/p' "$1/manifest.json" | head -n 1; }

# Runs the commands of a list PARALLEL at a time; each line is a learner invocation's arguments.
pairs() { # name:args lines on stdin
  local pids=() n=0
  while IFS= read -r line; do
    local name="${line%%:*}" args="${line#*:}"
    [ -f "$OUT/$name/done" ] && continue
    # shellcheck disable=SC2086
    ( "$BIN/learner" $args --out "$OUT/$name" >"$OUT/$name.log" 2>&1 && touch "$OUT/$name/done" ) &
    pids+=($!); n=$((n + 1))
    if [ "$n" -ge "$PARALLEL" ]; then wait "${pids[@]}" || true; pids=(); n=0; fi
  done
  [ "${#pids[@]}" -eq 0 ] || wait "${pids[@]}" || true
}

ILRL_LIST="${ILRL_ARMS:-geometry geo+objects geo+objects-raw geo+captions geo+objects+captions}"
read -r -a ILRL_ARMS <<<"${ILRL_LIST//,/ }"
if has ilrl; then
  for arm in "${ILRL_ARMS[@]}"; do
    echo "ilrl-$arm:--mode ilrl --features $F/$arm.r2rf --lr $ILRL_LR --iters 1000000 --minutes $MINUTES --force ${COMMON[*]}"
  done | pairs
  runs=()
  for arm in "${ILRL_ARMS[@]}"; do [ -f "$OUT/ilrl-$arm/metrics.jsonl" ] && runs+=(--run "$arm=$OUT/ilrl-$arm"); done
  "$BIN/learner" compare "${runs[@]}" "${SPLITS[@]}" --title "IL+RL from scratch, $MINUTES min each" --out "$OUT/ilrl"
fi

# The best IL+RL run on devunseen: its store is the one the speaker and the ablation use.
best_arm() {
  local best="" sr=-1
  for arm in "${ILRL_ARMS[@]}"; do
    local f="$OUT/ilrl-$arm/metrics.jsonl"
    [ -f "$f" ] || continue
    local s
    s=$(grep -o '"devunseen":{[^}]*"sr":[0-9.e-]*' "$f" | sed 's/.*"sr"://' | sort -g | tail -1)
    if [ -n "$s" ] && awk "BEGIN{exit !($s > $sr)}"; then best=$arm; sr=$s; fi
  done
  echo "$best"
}
BEST="${BEST:-$(best_arm)}"
[ -n "$BEST" ] || { echo "real.sh: no IL+RL run to build on (run the ilrl stage)" >&2; exit 1; }
STORE="$F/$BEST.r2rf"
echo "real.sh: best IL+RL features: $BEST" >&2

if has speaker && [ ! -f "$OUT/speaker/bleu.json" ]; then
  "$BIN/learner" speaker --data-dir "$DATA" --features "$STORE" --train-split devtrain \
    --eval-splits devval_seen,devunseen --select-split devval_seen --iters "$SPEAKER_ITERS" --eval-every 500 \
    --threads "$SPEAKER_THREADS" --seed "$SEED" --force --out "$OUT/speaker" >"$OUT/speaker.log" 2>&1
  "$BIN/evaluator" speak --checkpoint "$OUT/speaker/best" --data-dir "$DATA" --features "$STORE" \
    --split devval_seen --split devunseen --threads "$SPEAKER_THREADS" --out "$OUT/speaker" --json >"$OUT/speaker/bleu.json.tmp"
  mv "$OUT/speaker/bleu.json.tmp" "$OUT/speaker/bleu.json"
fi
# The baseline a speaker has to beat: each route given a random human instruction of devtrain.
if has speaker && [ ! -f "$OUT/speaker/random.json" ]; then
  "$BIN/evaluator" speak --random-from devtrain --data-dir "$DATA" --split devval_seen --split devunseen \
    --json >"$OUT/speaker/random.json.tmp"
  mv "$OUT/speaker/random.json.tmp" "$OUT/speaker/random.json"
fi

if has ablation; then
  [ -f "$DATA/R2R_devtrain.json" ] || exit 1
  [ -f "$OUT/R2R_aug_devtrain.json" ] || "$BIN/r2r" routes --data-dir "$DATA" --split devtrain --per-scan 100 --out "$OUT/R2R_aug_devtrain.json"
  [ -f "$OUT/R2R_explore_devunseen.json" ] || "$BIN/r2r" routes --data-dir "$DATA" --split devunseen --per-scan 100 --seed 1 \
    --out "$OUT/R2R_explore_devunseen.json"
  INIT="$OUT/ilrl-$BEST/best"
  # No --lr: IL+RL continued keeps the start's learning rate (--resume), and so do the BT
  # arms (--init without --lr trains at the checkpoint's rate).
  BT="--mode bt --init $INIT --speaker $OUT/speaker/best --features $STORE --iters 1000000 --minutes $MINUTES --force ${COMMON[*]}"
  for arm in ${ABLATION_ARMS//,/ }; do
    case "$arm" in
      ilrl)
        # IL+RL continued from the same best/ the BT arms start from: a copy of the run
        # whose last/ is its best/, resumed (its metrics.jsonl is cut back to best/'s iteration).
        if [ ! -d "$OUT/ablation-ilrl" ]; then
          cp -r "$OUT/ilrl-$BEST" "$OUT/ablation-ilrl"
          rm -rf "$OUT/ablation-ilrl/last" "$OUT/ablation-ilrl/done"
          cp -r "$OUT/ablation-ilrl/best" "$OUT/ablation-ilrl/last"
        fi
        echo "ablation-ilrl:--resume --iters 1000000 --minutes $MINUTES --threads 1 --seed $SEED" ;;
      bt-none|bt-feat|bt-untied|bt-tied) echo "ablation-$arm:$BT --aug-split $OUT/R2R_aug_devtrain.json --envdrop ${arm#bt-}" ;;
      preexplore) echo "ablation-preexplore:$BT --aug-split $OUT/R2R_explore_devunseen.json --envdrop tied" ;;
      *) echo "real.sh: unknown ablation arm $arm" >&2; exit 2 ;;
    esac
  done | pairs
  runs=()
  # IL+RL continued keeps the evaluations of the run it was copied from: count only its own
  # (after best/'s iteration); the BT arms number their iterations from 0.
  START=$(iteration_of "$INIT")
  for arm in ${ABLATION_ARMS//,/ }; do
    after=0
    [ "$arm" = ilrl ] && after="${START:-0}"
    [ -f "$OUT/ablation-$arm/metrics.jsonl" ] && runs+=(--run "$arm=$OUT/ablation-$arm,after=$after")
  done
  "$BIN/learner" compare "${runs[@]}" "${SPLITS[@]}" --title "From the best IL+RL checkpoint ($BEST), $MINUTES min each" --out "$OUT/ablation"
fi

# docs/results/$REPORT.md from what DIR holds.
{
  echo "# Real R2R with semantic views (issue 19)"
  echo
  echo "Written by \`${GIVEN}bash scripts/real.sh --out $OUT --minutes $MINUTES\` ($(date -u +%Y-%m-%d), $(git rev-parse --short HEAD))."
  echo "Data: devtrain → devunseen (6 held-out buildings, selection) and devval_seen; one libtorch thread per run, $PARALLEL run(s) at a time on 2 cores."
  echo
  for part in ilrl ablation; do
    [ -f "$OUT/$part.md" ] || continue
    sed '1s/^# /## /' "$OUT/$part.md"
    echo
    echo "![$part]($part.png)"
    echo
    cp "$OUT/$part.png" "docs/results/$REPORT-$part.png"
  done
  if [ -f "$OUT/speaker/bleu.json" ]; then
    # The iteration of the checkpoint scored (a speaker of another run may be linked in).
    SPOKE=$(iteration_of "$OUT/speaker/best")
    echo "## Speaker ($BEST features, best/ at iteration ${SPOKE:-?}, greedy)"
    echo
    echo "Corpus BLEU-4 (released convention) of one greedy instruction per route, against a random"
    echo "devtrain instruction per route (\`evaluator speak --random-from devtrain\`), and how many"
    echo "distinct instructions the speaker wrote:"
    echo
    python3 - "$OUT/speaker" <<'PY'
import collections, json, sys
d = sys.argv[1]
bleu = json.load(open(f"{d}/bleu.json"))
try:
    rand = json.load(open(f"{d}/random.json"))
except FileNotFoundError:
    rand = {}
print("| split | routes | speaker BLEU-4 | random instruction BLEU-4 | distinct instructions |")
print("|---|---|---|---|---|")
for split, b in bleu.items():
    gen = json.load(open(f"{d}/R2R_{split}_speaker.json"))
    texts = {(r["instructions"][0] if isinstance(r["instructions"], list) else r["instructions"]) for r in gen}
    r = rand.get(split, {}).get("bleu")
    print(f"| {split} | {b['paths']} | {b['bleu']:.3f} | {'–' if r is None else f'{r:.3f}'} | {len(texts)} |")
PY
  fi
} > "docs/results/$REPORT.md.tmp"
sed "s/!\[\(.*\)\](\(.*\)\.png)/![\1]($REPORT-\2.png)/" "docs/results/$REPORT.md.tmp" > "docs/results/$REPORT.md"
rm "docs/results/$REPORT.md.tmp"
echo "real.sh: docs/results/$REPORT.md written" >&2
