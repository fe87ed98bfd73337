#!/usr/bin/env bash
# The fused update beside PyTorch's, back to back on one machine: the Rust bench, then
# bench/torch_update.py for each thread count and Adam implementation, then the Rust bench again
# (so drift on a shared machine shows). PyTorch is not needed by CI.
#
#   PYTHON=/path/to/venv/bin/python bash bench/side_by_side.sh > side-by-side.log
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
cargo bench -p crl-learner --bench update --no-run --locked
bench=$(ls -t target/release/deps/update-* | grep -v '\.d$' | head -1)
echo "== $(date -u) host: $(nproc) vCPU, $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2)"
echo "== rust bench (1)"; "$bench"
for t in 1 2; do
  for adam in plain foreach fused; do
    echo "== torch threads=$t adam=$adam"; "$PYTHON" bench/torch_update.py --threads "$t" --adam "$adam"
  done
done
echo "== rust bench (2)"; "$bench"
echo "== end $(date -u)"
