#!/usr/bin/env bash
# One device call: the lane-major Pallas kernel on one GPU (see RESULTS.md, "GPU: the Pallas
# kernel"): throughput and accuracy against the vmapped scan in the same run, then experiment A
# at paper scale (200 iterations, measured) and per-iteration time against swarm size, and MJX.
# Record with: python benchmarks/record_gpu_pallas.py --dir DIR (DIR = the returned files).
# Usage (on the device machine, from the repo root, .whl/ carried): bash benchmarks/gpu_pallas_run.sh
set -u
source benchmarks/gpu_env.sh
echo "== pallas throughput $(date +%T)" | tee -a $OUT/gpu.txt
timeout ${T1:-210} python3 benchmarks/bench_gpu_peers.py --json $OUT/gpu_pallas.json \
  --skip flexjax,mjx,diffrax --pallas-batches ${BATCHES:-1024,65536} --pallas-blocks ${BLOCKS:-32} \
  --pallas-dtypes float64 2>&1 | log gpu_pallas.log
echo "== expA $(date +%T)" | tee -a $OUT/gpu.txt
timeout ${T2:-270} python3 benchmarks/bench_gpu.py --skip-throughput --expa-iterations 200 \
  --expa-dts 0.0125 --swarms ${SWARMS:-1,64,1024,4096} --json $OUT/pso_pallas.json 2>&1 | log pso_pallas.log
echo "== mjx $(date +%T)" | tee -a $OUT/gpu.txt
timeout ${T3:-100} python3 benchmarks/bench_gpu_peers.py --json $OUT/gpu_mjx.json \
  --skip flexjax,pallas,diffrax --mjx-steps-ms 2 --mjx-batches 4096 2>&1 | log gpu_mjx.log
echo "== end $(date +%T)" | tee -a $OUT/gpu.txt
