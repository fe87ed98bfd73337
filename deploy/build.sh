#!/usr/bin/env bash
# Builds the two images from a clean state: the release binary, the base image when missing,
# then `continuum-rl-learner` and `continuum-rl-worker` (tag ${TAG:-latest}).
#
#   deploy/build.sh            (BASE_IMAGE=... for another base, TAG=... for another tag)
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
repo="$(dirname "$here")"
base="${BASE_IMAGE:-debian:bookworm-slim}"
tag="${TAG:-latest}"
(cd "$repo" && cargo build --release --locked -p crl-learner --bin crl)
"$here/base-image.sh" "$base"
ctx="$here/context"
rm -rf "$ctx"
mkdir -p "$ctx/configs"
cp "$repo/target/release/crl" "$ctx/crl"
strip "$ctx/crl" 2>/dev/null || true
cp "$here"/configs/*.toml "$ctx/configs/"
for target in learner rollout-worker; do
    name="continuum-rl-${target/rollout-/}"
    docker build -q --build-arg BASE_IMAGE="$base" --target "$target" -t "$name:$tag" -f "$here/Dockerfile" "$ctx" >/dev/null
    echo "image $name:$tag ($(docker image inspect -f '{{.Size}}' "$name:$tag") bytes)"
done
