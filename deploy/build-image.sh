#!/usr/bin/env bash
# Builds the envdrop image (every binary, libtorch, and the shared libraries they load)
# FROM scratch, so no registry is needed: `bash deploy/build-image.sh [--tag T] [--profile P]`
# (the cargo profile of its binaries: release by default; the test suite's image is `ci`).
# Prints the image's size and the build's wall time.
set -euo pipefail
tag=envdrop:latest
profile=release
while [ $# -gt 0 ]; do
  case "$1" in
    --tag) tag="$2"; shift 2 ;;
    --profile) profile="$2"; shift 2 ;;
    *) echo "build-image.sh: unknown argument $1 (expected --tag T or --profile P)" >&2; exit 2 ;;
  esac
done
started=$SECONDS
. "$(dirname "${BASH_SOURCE[0]}")/../scripts/setup.sh" || exit 1
cd "$ENVDROP_ROOT"
command -v docker >/dev/null || { echo "build-image.sh: docker not found" >&2; exit 1; }
cargo build --profile "$profile" --bins
bin="target/$([ "$profile" = dev ] && echo debug || echo "$profile")"
binaries=(learner actor r2r evaluator speaker-service)
ctx=target/image
rm -rf "$ctx"
mkdir -p "$ctx/rootfs/opt/envdrop/bin" "$ctx/rootfs/opt/envdrop/lib" "$ctx/rootfs/etc" \
  "$ctx/writable/data/runs" "$ctx/writable/world" "$ctx/writable/tmp"
chmod 1777 "$ctx/writable/tmp"
# Owned by the image's user: a named volume mounted on /data, /data/runs or /world starts
# with this owner, so the processes can write it.
cp deploy/Dockerfile "$ctx/"
for b in "${binaries[@]}"; do
  cp "$bin/$b" "$ctx/rootfs/opt/envdrop/bin/"
done
# Every library the binaries load, as the loader finds them here: libtorch's own (under
# .venv) go to /opt/envdrop/lib, where the binaries' $ORIGIN/../lib RUNPATH looks; the
# system's keep their paths (the image has no other copy of them).
libs=$(for b in "${binaries[@]}"; do ldd "$bin/$b"; done | awk '/=> not found/ {print "MISSING " $1} /=> \// {print $3} /^\s*\/.*ld-linux/ {print $1}' | sort -u)
if grep -q MISSING <<<"$libs"; then
  echo "build-image.sh: libraries the binaries need are missing: $(grep MISSING <<<"$libs" | tr '\n' ' ')" >&2
  exit 1
fi
for lib in $libs; do
  case "$lib" in
    "$ENVDROP_ROOT"/*) cp -L "$lib" "$ctx/rootfs/opt/envdrop/lib/" ;;
    *) mkdir -p "$ctx/rootfs$(dirname "$lib")"; cp -L "$lib" "$ctx/rootfs$lib" ;;
  esac
done
# The loader looks for itself at /lib64 on x86_64.
if [ -e /lib64/ld-linux-x86-64.so.2 ] && [ ! -e "$ctx/rootfs/lib64/ld-linux-x86-64.so.2" ]; then
  mkdir -p "$ctx/rootfs/lib64"; cp -L /lib64/ld-linux-x86-64.so.2 "$ctx/rootfs/lib64/"
fi
printf 'root:x:0:0:root:/:/sbin/nologin\nenvdrop:x:10001:10001:envdrop:/data:/sbin/nologin\n' >"$ctx/rootfs/etc/passwd"
printf 'root:x:0:\nenvdrop:x:10001:\n' >"$ctx/rootfs/etc/group"
printf 'hosts: files dns\n' >"$ctx/rootfs/etc/nsswitch.conf"
docker build --quiet --label org.envdrop.image=1 \
  --label "org.envdrop.version=$("$bin/learner" --version | awk '{print $2}')" \
  -t "$tag" "$ctx" >/dev/null
rm -rf "$ctx"
size=$(docker image inspect "$tag" --format '{{.Size}}')
echo "build-image.sh: $tag built in $((SECONDS - started)) s, $((size / 1000000)) MB"
