#!/usr/bin/env bash
# Session 25 device call: experiment A's windowed CP-PSO program (paper_a, gl3 12.5 ms,
# "pallas-stages", 200 iterations x 64) compiled and run in fresh processes, one per entry of
# RUNS ("LABEL:SOURCE:WINDOWS[:KERNEL]", SOURCE a folder holding a flexjax/ to import, "." the
# checkout, KERNEL the simulation.kernel, default pallas-stages),
# with XLA's compile timers on (TF_CPP_VMODULE) so that the log shows HLO passes, IR emission
# and the Triton kernel's ptxas. Writes one summary line a run to $OUT/summary.txt and its timer
# lines to $OUT/timers.txt (the full logs stay on the device: few files come back).
# Usage (device machine, repo root, .whl/ carried): RUNS="new:.:29 old:bench_tmp/orig:29" \
#   REPEATS=2 bash benchmarks/gpu_s25_compile.sh
set -u
source benchmarks/gpu_env.sh
for k in $(seq 1 ${REPEATS:-1}); do
  for run in ${RUNS}; do
    IFS=: read -r label src windows kernel <<< "$run"
    log_file=/tmp/${label}_r$k.log
    PYTHONPATH=/tmp/site:$PWD/$src TF_CPP_MIN_LOG_LEVEL=0 \
      TF_CPP_VMODULE=gpu_compiler=1,compile_module_to_llvm_ir=1 \
      timeout ${T_RUN:-120} python3 benchmarks/bench_gpu.py --skip-throughput --skip-shipped \
      --expa-iterations 200 --expa-dts 0.0125 --swarms "" --kernel ${kernel:-pallas-stages} \
      --windows $windows > $log_file 2>&1
    line=$(grep "exp A paper scale" $log_file | sed 's/.*compile_s/compile_s/' | cut -c1-140)
    times=$(grep -o "RunHloPasses for jit_unbatched time: [0-9.]* [a-z]*\|IR emission for jit_unbatched time: [0-9.]* [a-z]*" $log_file | sed 's/ for jit_unbatched time://' | tr '\n' ' ')
    echo "$label r$k W=$windows $line | $times" | tee -a $OUT/summary.txt
    { echo "== $label r$k"; grep -v "gpu_compiler.cc:593" $log_file | grep -i "time:\|spill\|error" | cut -c1-220; } >> $OUT/timers.txt
  done
done
