#!/usr/bin/env bash
# Device calls of session 5: the Newton solver A/B with a kernel profile, the scaling curves
# (batch, waypoints, joints, horizon) and experiment A. STAGES picks which (default all):
#   solver   bench_newton_solver.py: lu against eigen, batches 1 .. 65,536, profile at 4,096
#   scaling  bench_scaling.py on the GPU, batch curve to 65,536, other curves at batch 4,096
#   expa     bench_gpu.py: experiment A 200 × 64 at gl3 12.5 ms, per-iteration time vs swarm
#   expa_ew  the same with the elementwise small contractions (_small.SMALL_DOTS)
#   compile  bench_compile.py: CP-PSO's two programs compiled in turn and at once
#   solver_cb, expa_cb  solver and expa_ew with the scan's while loop captured in the CUDA graph
#            (XLA_FLAGS=$CB_FLAGS): no per-step condition copied back to the host
# Usage (device machine, repo root, .whl/ carried): STAGES="solver scaling" bash benchmarks/gpu_s5_run.sh
set -u
source benchmarks/gpu_env.sh
CB_FLAGS=${CB_FLAGS:---xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CONDITIONAL,WHILE --xla_gpu_graph_min_graph_size=1}
for stage in ${STAGES:-solver scaling expa}; do
  echo "== $stage $(date +%T)" | tee -a $OUT/gpu.txt
  case $stage in
    solver_cb) XLA_FLAGS="$CB_FLAGS" timeout ${T_SOLVER:-200} python3 benchmarks/bench_newton_solver.py \
              --json $OUT/newton_solver_cb.json --batches ${BATCHES_CB:-1,4096} \
              --variants ${VARIANTS_CB:-eigen:dot,eigen:elementwise} 2>&1 | log newton_solver_cb.log ;;
    expa_cb) XLA_FLAGS="$CB_FLAGS" timeout ${T_EXPA:-200} python3 benchmarks/bench_gpu.py --skip-throughput \
              --skip-shipped --expa-iterations 200 --expa-dts 0.0125 --swarms ${SWARMS:-1,64,1024,4096} \
              --small-dots ${CB_DOTS:-elementwise} --json $OUT/pso_cb.json 2>&1 | log pso_cb.log ;;
    solver) timeout ${T_SOLVER:-200} python3 benchmarks/bench_newton_solver.py \
              --json $OUT/newton_solver.json --batches ${BATCHES:-1,1024,16384,65536} \
              --variants ${VARIANTS:-lu:dot,eigen:dot,eigen:elementwise} \
              --profile ${PROFILE:-4096} 2>&1 | log newton_solver.log ;;
    scaling) timeout ${T_SCALING:-240} python3 benchmarks/bench_scaling.py --max-batch 65536 \
              --batch ${SCALING_BATCH:-4096} --json $OUT/scaling_gpu.json \
              --png $OUT/scaling_gpu.png 2>&1 | log scaling.log ;;
    expa|expa_ew) dots=dot; [ $stage = expa_ew ] && dots=elementwise
          timeout ${T_EXPA:-200} python3 benchmarks/bench_gpu.py --skip-throughput --skip-shipped \
              --expa-iterations 200 --expa-dts 0.0125 --swarms ${SWARMS:-1,64,1024,4096} \
              --small-dots $dots --json $OUT/pso_$dots.json 2>&1 | log pso_$dots.log ;;
    compile) timeout ${T_COMPILE:-100} python3 benchmarks/bench_compile.py --repeats 2 \
              --json $OUT/compile.json 2>&1 | log compile.log ;;
  esac
done
echo "== end $(date +%T)" | tee -a $OUT/gpu.txt
