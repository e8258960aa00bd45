#!/usr/bin/env bash
# The cluster test: the image from deploy/build-image.sh, a private Docker network, a
# learner, a speaker service and three actor containers, all over TLS with a token;
# synchronous back translation with tied environmental dropout on a tiny synthetic world.
#   1. the run reaches its iteration count and its metrics.jsonl equals the in-process
#      run's; an actor with a wrong token and one with another CA's certificate are
#      refused, logged and counted, and nothing they sent is applied;
#   2. an actor killed mid-run (docker kill): the run finishes, metrics equal;
#   3. an actor cut off (docker pause) longer than --actor-timeout: its orders
#      are reassigned, it works again when thawed, metrics equal;
#   4. the learner killed, restarted with --resume from its volume: the actors reconnect
#      by themselves, the run ends at its iteration count and equals the uninterrupted run;
#   5. the speaker service restarted during back translation: no iteration fails;
#   6. everything made here (containers, network, volume, image: labelled) is removed,
#      pass or fail.
# Prints the wall time of each step. `bash deploy/test-cluster.sh [--image TAG] [--profile P]`:
# the binaries of cargo profile P (release by default; scripts/test.sh's are `ci`); with
# --image, an image that deploy/build-image.sh already built for this test (scripts/test.sh
# builds it while the unit tests run) is used instead of building one; either way the test
# removes the image when it ends.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
run_id="$$-$(date +%s)"
label="org.envdrop.test=cluster-$run_id"
image="envdrop-cluster-test:$run_id"
prebuilt=
profile=release
while [ $# -gt 0 ]; do
  case "$1" in
    --image) image="$2"; prebuilt=1; shift 2 ;;
    --profile) profile="$2"; shift 2 ;;
    *) echo "test-cluster.sh: unknown argument $1 (expected --image TAG or --profile P)" >&2; exit 2 ;;
  esac
done
net="envdrop-cluster-$run_id"
vol="envdrop-cluster-$run_id"
tmp="$(mktemp -d)"
iters=16
started=$SECONDS
step_start=$SECONDS
step() { echo "test-cluster: $1 ($((SECONDS - step_start)) s)"; step_start=$SECONDS; }
fail() { echo "test-cluster: FAILED: $*" >&2; exit 1; }

cleanup() {
  local rc=$?
  if [ $rc -ne 0 ]; then
    for c in $(docker ps -aq --filter "label=$label" 2>/dev/null); do
      echo "--- $(docker inspect --format '{{.Name}}' "$c"): last lines" >&2
      docker logs --tail 15 "$c" 2>&1 | sed 's/^/    /' >&2 || true
    done
  fi
  docker ps -aq --filter "label=$label" | xargs -r docker rm -f >/dev/null 2>&1 || true
  docker network ls -q --filter "label=$label" | xargs -r docker network rm >/dev/null 2>&1 || true
  docker volume ls -q --filter "label=$label" | xargs -r docker volume rm >/dev/null 2>&1 || true
  docker image rm -f "$image" >/dev/null 2>&1 || true
  rm -rf "$tmp"
  left=$(docker ps -aq --filter "label=$label" | wc -l)
  echo "test-cluster: cleaned up ($left containers left); $( [ $rc -eq 0 ] && echo passed || echo failed) in $((SECONDS - started)) s"
  exit $rc
}
trap cleanup EXIT
trap 'exit 130' INT TERM

if ! command -v docker >/dev/null || ! docker info >/dev/null 2>&1; then
  # A laptop without Docker skips, saying why; CI, where Docker is provided, fails.
  [ "${CI:-}" = true ] && fail "no Docker daemon answers (CI=true: the cluster test must run)"
  echo "test-cluster: SKIPPED: no Docker daemon answers here" >&2
  trap - EXIT
  rm -rf "$tmp"
  exit 0
fi

if [ -z "$prebuilt" ]; then
  bash "$root/deploy/build-image.sh" --profile "$profile" --tag "$image"
  step "image built"
fi
docker image inspect "$image" >/dev/null || fail "no image $image"

# The image's binaries run (and say their version).
docker run --rm --label "$label" --network none "$image" learner --version | grep -q '^learner ' ||
  fail "learner --version in the image"
docker run --rm --label "$label" --network none "$image" actor --version >/dev/null
# A moved copy of the binaries finds libtorch by its $ORIGIN-relative RUNPATH... through
# the image: its binaries have no LD_LIBRARY_PATH and no path of this checkout.
docker run --rm --label "$label" --network none -e LD_LIBRARY_PATH= "$image" evaluator --version >/dev/null

# A tiny world (2 training buildings, 1 held out, 16-d features), certificates, tokens.
"$root/target/$([ "$profile" = dev ] && echo debug || echo "$profile")/r2r" synth --seed 2 --out "$tmp/world" --buildings 2 --unseen-buildings 1 \
  --feature-dim 16 --train-routes 12 --val-seen-routes 3 --val-unseen-routes 6 >/dev/null
bash "$root/deploy/tls/dev-certs.sh" "$tmp/tls" >/dev/null
bash "$root/deploy/tls/dev-certs.sh" "$tmp/other" >/dev/null # another CA, another token
chmod -R a+rX "$tmp"
chmod a+r "$tmp"/tls/* "$tmp"/other/* # the containers run as uid 10001
docker network create --label "$label" "$net" >/dev/null
docker volume create --label "$label" "$vol" >/dev/null
mounts=(-v "$tmp/world:/world:ro" -v "$tmp/tls:/tls:ro" -v "$tmp/other:/other:ro" -v "$vol:/data")
# The small model (the paper's architecture at 32/64-d): this test is about the cluster.
small=(--data-dir /world --eval-every 2 --batch 6 --threads 1 --min-count 1 --model small)

# Runs a one-off container to its end.
once() { docker run --rm --label "$label" --network none "${mounts[@]}" "$image" "$@" >/dev/null 2>"$tmp/once.log" ||
  { cat "$tmp/once.log" >&2; fail "$*"; }; }
once learner "${small[@]}" --iters 2 --out /data/init
once learner speaker "${small[@]}" --iters 4 --out /data/spk
bt=(--mode bt --init /data/init/best --speaker /data/spk/best --envdrop tied)
docker run --label "$label" --name "ref-$run_id" --network none "${mounts[@]}" "$image" \
  learner "${small[@]}" "${bt[@]}" --iters "$iters" --out /data/ref >/dev/null 2>&1 || fail "the in-process run"
docker cp "ref-$run_id:/data/ref/metrics.jsonl" "$tmp/ref.jsonl"
docker cp "ref-$run_id:/data/ref/last/model.safetensors" "$tmp/ref.safetensors"
step "follower, speaker and the in-process BT run ($iters iterations) trained in containers"

server_tls=(--tls-cert /tls/server.pem --tls-key /tls/server.key --auth-token-file /tls/token)
client_tls=(--tls-ca /tls/ca.pem --tls-cert /tls/client.pem --tls-key /tls/client.key --auth-token-file /tls/token)
start() { # name, [docker run options...] program args...
  local name=$1 opts=(); shift
  while [[ "$1" == -* ]]; do opts+=("$1" "$2"); shift 2; done
  docker run -d --label "$label" --name "$name-$run_id" --network "$net" --network-alias "$name" \
    "${opts[@]}" "${mounts[@]}" "$image" "$@" >/dev/null
}
speaker() { start speaker speaker-service --checkpoint /data/spk/best --data-dir /world \
  --listen 0.0.0.0:50052 "${server_tls[@]}"; }
learner() { # out folder, extra flags...
  local out=$1; shift
  start learner learner "${small[@]}" "${bt[@]}" --iters "$iters" --out "/data/$out" \
    --transport grpc --listen 0.0.0.0:50051 "${server_tls[@]}" --tls-client-ca /tls/ca.pem \
    --speaker-endpoint grpcs://speaker:50052 --actor-timeout 3 --save-every 1 "$@"
}
actor() { # index, extra flags (default: the good client credentials)
  local i=$1; shift
  local creds=("${client_tls[@]}")
  [ $# -gt 0 ] && creds=("$@")
  # --retry-max 0.5: an actor thawed (3.) or one whose learner restarted (4.) is back well before the short run ends.
  start "actor$i" -e RUST_LOG=info,transport::worker=debug actor --learner grpcs://learner:50051 --data-dir /world --threads 1 \
    --name "actor$i" --retry-max 0.5 "${creds[@]}"
}
# A container's log so far (read whole: `docker logs | grep -q` would end docker logs with
# SIGPIPE, a failed pipeline under pipefail).
logs() { docker logs "$1-$run_id" 2>&1; }
wait_log() { # container, pattern, seconds[, since (a docker logs --since time)]
  local deadline=$((SECONDS + $3)) since=()
  [ $# -gt 3 ] && since=(--since "$4")
  until grep -qE -- "$2" <<<"$(docker logs "${since[@]}" "$1-$run_id" 2>&1)"; do
    [ $SECONDS -lt $deadline ] || fail "$1 did not log /$2/ within $3 s${4:+ after $4}"
    sleep 0.2
  done
}
finish() { # waits for the learner, checks its metrics against the in-process run's
  local out=$1 what=$2 code
  code=$(timeout 600 docker wait "learner-$run_id") || fail "$what: the learner did not finish"
  [ "$code" = 0 ] || fail "$what: the learner exited with $code"
  docker cp "learner-$run_id:/data/$out/metrics.jsonl" "$tmp/$out.jsonl"
  docker cp "learner-$run_id:/data/$out/last/model.safetensors" "$tmp/$out.safetensors"
  cmp -s "$tmp/$out.jsonl" "$tmp/ref.jsonl" || { diff "$tmp/ref.jsonl" "$tmp/$out.jsonl" | head -5 >&2; fail "$what: metrics.jsonl differs from the in-process run's"; }
  cmp -s "$tmp/$out.safetensors" "$tmp/ref.safetensors" || fail "$what: the final weights differ"
  summary=$(grep "distributed rollouts" <<<"$(logs learner)" | tail -1)
  echo "    $summary" | sed 's/.*distributed rollouts/    distributed rollouts/'
}
field() { sed -nE "s/.*[ ]$1=([0-9]+).*/\1/p" <<<"$summary"; }
cluster() { speaker; learner "$1"; for i in 1 2 3; do actor $i; done; } # speaker, learner (out folder), 3 actors
stop_all() { docker ps -aq --filter "label=$label" --filter "name=(actor|learner|speaker)" | xargs -r docker rm -f >/dev/null; }

# 1. A clean run, with two actors that must be refused beside it.
cluster run1
actor bad-token --tls-ca /tls/ca.pem --tls-cert /tls/client.pem --tls-key /tls/client.key --auth-token-file /other/token
actor other-ca --tls-ca /tls/ca.pem --tls-cert /other/client.pem --tls-key /other/client.key --auth-token-file /tls/token
wait_log actorbad-token "Unauthenticated|bearer token" 120
wait_log actorother-ca "waiting for the learner" 120
finish run1 "the clean run"
[ "$(field applied)" = $((iters * 4)) ] || fail "applied $(field applied), expected $((iters * 4)) (each order once)"
[ "$(field rejected)" = 0 ] || fail "records rejected in the clean run"
[ "$(field refused_tokens)" -ge 1 ] || fail "the wrong token was not counted"
[ "$(field refused_handshakes)" -ge 1 ] || fail "the other CA's certificate was not counted"
grep -q "TLS handshake refused" <<<"$(logs learner)" || fail "no refused handshake in the learner's log"
step "1. clean run over 3 actor containers equals in-process; wrong token and other CA refused ($(field refused_tokens) requests, $(field refused_handshakes) handshakes)"
stop_all

# 2., 3., 5. One run with the faults: an actor killed, one cut off, the speaker restarted.
cluster run2
wait_log learner "evaluation iter=2 " 120
docker kill "actor1-$run_id" >/dev/null
step "2. actor1 killed at iteration 2"
wait_log learner "evaluation iter=4 " 120
# Cut actor2 off while it holds an order: paused, its log says what it holds (an order taken,
# "took order=N", and not yet submitted); otherwise let it go on and look again. Actors take
# orders when they ask, so an idle actor cut off has nothing to reassign.
held=
for _ in $(seq 1 150); do
  docker pause "actor2-$run_id" >/dev/null
  last=$(grep -E "(took|submitted) order=" <<<"$(logs actor2)" | tail -1)
  if [[ "$last" == *"took order="* ]]; then held=${last##*order=}; break; fi
  docker unpause "actor2-$run_id" >/dev/null
  sleep 0.1
done
[ -n "$held" ] || fail "actor2 was never seen holding an order"
# It stays paused (unreachable, its connection silent) until the learner gives its order to
# another actor. Not `docker network disconnect`/`connect`: a container taken off its only
# network and put back resolved no name afterwards on one Docker Engine here (its every
# attempt a "dns error" until the run ended), which tests Docker, not the actor.
# The learner's own line for actor2's order (its closing summary's "reassigned=0" must not
# match, nor the line for an order actor1 held when it was killed).
wait_log learner "work order reassigned.* name=\"actor2\"" 60
thawed=$(date -u +%Y-%m-%dT%H:%M:%SZ)
docker unpause "actor2-$run_id" >/dev/null
wait_log actor2 "submitted|registered" 60 "$thawed"
step "3. actor2 frozen until its order was reassigned, then thawed: it works again"
wait_log learner "evaluation iter=6 " 120
docker restart -t 2 "speaker-$run_id" >/dev/null
step "5. speaker-service restarted at iteration 6"
finish run2 "the run with faults"
[ "$(field applied)" = $((iters * 4)) ] || fail "applied $(field applied), expected $((iters * 4))"
[ "$(field reassigned)" -ge 1 ] || fail "no order reassigned"
step "2, 3, 5. the run with faults equals in-process (reassigned $(field reassigned))"
stop_all

# 4. The learner killed once last/ holds an iteration, restarted with --resume.
cluster run4
wait_log learner "evaluation iter=4 " 120
docker kill "learner-$run_id" >/dev/null
docker rm "learner-$run_id" >/dev/null
start learner learner --out /data/run4 --resume --iters "$iters" --threads 1 --transport grpc --listen 0.0.0.0:50051 "${server_tls[@]}" \
  --tls-client-ca /tls/ca.pem --speaker-endpoint grpcs://speaker:50052 --actor-timeout 3 --save-every 1
finish run4 "the resumed run"
[ "$(field registered)" -ge 3 ] || fail "the actors did not all register with the restarted learner"
step "4. learner killed at iteration 4 and resumed from its volume: equals the uninterrupted run, $(field registered) actors came back"
