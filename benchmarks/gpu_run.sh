#!/usr/bin/env bash
# One device call: throughput and experiment timings on the GPU (see RESULTS.md).
# Usage (on the device machine, from the repo root): bash benchmarks/gpu_run.sh STAGE...
set -u
source benchmarks/gpu_env.sh
export FLEXJAX_CACHE_DIR=/tmp/jaxcache
for stage in "$@"; do
  echo "== $stage $(date +%T)" | tee -a $OUT/gpu.txt
  case "$stage" in
  throughput)
    timeout 200 python3 benchmarks/bench_gpu.py --skip-pso --batches 1024,16384,65536 --json $OUT/bench_gpu.json 2>&1 | log bench_gpu.log ;;
  fast_a)
    timeout 240 python3 -m flexjax.cli optimize fast_a --seeds 0-7 --out /tmp/runs/fast_a --quiet --set simulation.newton_iterations=1 2>&1 | log experiments.log
    tar -czf $OUT/runs.tar.gz -C /tmp runs ;;
  paper_a)
    timeout 360 python3 -m flexjax.cli optimize paper_a --seeds 0-7 --out /tmp/runs/paper_a --quiet --no-figures 2>&1 | log experiments.log
    tar -czf $OUT/runs_paper_a.tar.gz -C /tmp runs ;;
  expA_scale)
    timeout 200 python3 benchmarks/bench_gpu.py --batches 64 --swarms 1,64,1024,4096 --json $OUT/bench_gpu_pso.json 2>&1 | log bench_gpu.log ;;
  esac
done
