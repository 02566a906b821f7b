#!/usr/bin/env bash
# One device call: bench_gpu_peers.py (flexjax vs MJX vs diffrax on one GPU, see RESULTS.md).
# Usage (on the device machine, from the repo root, .whl/ carried): bash benchmarks/gpu_peers_run.sh
set -u
source benchmarks/gpu_env.sh
timeout ${GPU_PEERS_TIMEOUT:-540} python3 benchmarks/bench_gpu_peers.py --json $OUT/gpu_peers.json \
  --mjx-steps-ms 2,3,4 "$@" 2>&1 | log gpu_peers.log
