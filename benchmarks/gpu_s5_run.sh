#!/usr/bin/env bash
# Device calls of sessions 5-6: step variants with a kernel profile, the scaling curves (batch,
# waypoints, joints, horizon), experiment A and CP-PSO's compile time. STAGES picks which
# (default "solver scaling expa"):
#   solver   bench_newton_solver.py: step variants (VARIANTS) against batch, profile at PROFILE
#   scaling  bench_scaling.py on the GPU, batch curve to 65,536, other curves at batch 4,096,
#            with SCALING_KERNEL (default vmap: the scan; pallas, pallas-stages, llvm)
#   expa     bench_gpu.py: experiment A 200 × 64 at gl3 12.5 ms, per-iteration time vs swarm
#   expa_ew  the same with the elementwise small contractions (_small.SMALL_DOTS)
#   compile  bench_compile.py: CP-PSO's programs, two fitness call sites against one
#   pallas   bench_gpu_peers.py: the lane-major Pallas kernel (stages looped, session 8) against
#            the vmapped scan at the largest batch, in the same run
#   expa_pallas  bench_gpu.py's experiment A and per-iteration time vs swarm with the kernel
#            (simulation.kernel = "pallas"); compare with expa / expa_ew of the same call
#   expa_stages  the same with the kernel's stages layout (simulation.kernel = "pallas-stages")
#   expa_blocks  experiment A and the swarm of 64 with "pallas-stages" at each Pallas block of
#            EXPA_BLOCKS (default "8 16"; expa_stages is block 32): programs of fewer lanes
#            spread 64 particles over more SMs
#   llvm     bench_gpu_peers.py: the NVPTX-compiled lane program (flexjax.gpu_kernel, session 13),
#            threads per block LLVM_BLOCKS, against the vmapped scan at the largest batch
#   expa_llvm  bench_gpu.py's experiment A with it (simulation.kernel = "llvm")
#   compile_parts  bench_gpu_compile_parts.py: the Pallas fitness's compile split into the whole
#            CP-PSO loop, the fitness (closed over, problem as argument) and the simulation alone
#            (fitness's problem, bench_gpu_peers.py's problem), each in a fresh process (session
#            21: the fitness > 65 s; session 22, deviceless on the CPU: the lane inputs' stack
#            fused with M̄'s expressions, fixed by a barrier)
#   optimize  the default `flexjax optimize` (fast_a) with each of OPT_KERNELS (default "scan
#            pallas-stages pallas"), cold (FLEXJAX_CACHE_DIR empty) then warm, wall time of the whole
#            run: the figures that decide simulation.kernel = "auto" on a GPU
#   configs  every shipped config of SMOKE_CONFIGS through `flexjax optimize` with the default
#            kernel ("auto") at SMOKE_SET (default 2 iterations), three processes at a time
#            (XLA_PYTHON_CLIENT_PREALLOCATE=false): exit status, wall time, the kernel it ran and
#            its result line; that "auto" builds and runs on a GPU for every config
#   expa_windows  experiment A and the swarm of 64 with "pallas-stages" and simulation.windows
#            W for each W of EXPA_WINDOWS (default "11 29 55"; session 24, flexjax.windows)
#   solver_cb, expa_cb  solver and expa_ew with the scan's while loop captured in the CUDA graph
#            (XLA_FLAGS=$CB_FLAGS): no per-step condition copied back to the host
# Usage (device machine, repo root, .whl/ carried): STAGES="solver scaling" bash benchmarks/gpu_s5_run.sh
set -u
source benchmarks/gpu_env.sh
CB_FLAGS=${CB_FLAGS:---xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CONDITIONAL,WHILE --xla_gpu_graph_min_graph_size=1}

solver() {  # NAME ARGS...: bench_newton_solver.py into $OUT/NAME.json and NAME.log
  local name=$1; shift
  timeout ${T_SOLVER:-200} python3 benchmarks/bench_newton_solver.py --json $OUT/$name.json "$@" \
    2>&1 | log $name.log
}

expa() {  # DOTS NAME [ARGS]: bench_gpu.py's experiment A into $OUT/NAME.json and NAME.log
  local dots=$1 name=$2; shift 2
  timeout ${T_EXPA:-200} python3 benchmarks/bench_gpu.py --skip-throughput --skip-shipped \
    --expa-iterations 200 --expa-dts 0.0125 --swarms ${SWARMS:-1,64,1024,4096} \
    --small-dots $dots --json $OUT/$name.json "$@" 2>&1 | log $name.log
}

for stage in ${STAGES:-solver scaling expa}; do
  echo "== $stage $(date +%T)" | tee -a $OUT/gpu.txt
  case $stage in
    solver) solver newton_solver --batches ${BATCHES:-1,1024,16384,65536} \
              --variants ${VARIANTS:-lu:dot,eigen:dot,eigen:elementwise} --profile ${PROFILE:-4096} ;;
    solver_cb) XLA_FLAGS="$CB_FLAGS" solver newton_solver_cb --batches ${BATCHES_CB:-1,4096} \
              --variants ${VARIANTS_CB:-eigen:dot,eigen:elementwise} ;;
    scaling) timeout ${T_SCALING:-240} python3 benchmarks/bench_scaling.py --max-batch 65536 \
              --batch ${SCALING_BATCH:-4096} --kernel ${SCALING_KERNEL:-vmap} --json $OUT/scaling_gpu.json \
              --png $OUT/scaling_gpu.png 2>&1 | log scaling.log ;;
    compile_parts) timeout ${T_PARTS:-300} python3 benchmarks/bench_gpu_compile_parts.py \
              --config ${PARTS_CONFIG:-paper_a} --kernel ${PARTS_KERNEL:-pallas-stages} \
              --parts ${PARTS:-advance,closed,simulate} --timeout ${PARTS_TIMEOUT:-90} \
              --json $OUT/compile_parts.json 2>&1 | log compile_parts.log ;;
    expa) expa dot pso_dot ;;
    expa_ew) expa elementwise pso_elementwise ;;
    expa_cb) XLA_FLAGS="$CB_FLAGS" expa ${CB_DOTS:-elementwise} pso_cb ;;
    expa_pallas) expa dot pso_pallas --kernel pallas ;;
    expa_stages) expa dot pso_stages --kernel pallas-stages ;;
    expa_blocks) for b in ${EXPA_BLOCKS:-8 16}; do
                   SWARMS=64 expa dot pso_stages_b$b --kernel pallas-stages --pallas-block $b
                 done ;;
    pallas) timeout ${T_PALLAS:-200} python3 benchmarks/bench_gpu_peers.py --json $OUT/gpu_pallas.json \
              --skip flexjax,mjx,diffrax --pallas-batches ${PALLAS_BATCHES:-4096,65536} \
              --pallas-blocks ${PALLAS_BLOCKS:-32,stages:8} --pallas-dtypes ${PALLAS_DTYPES:-float64} \
              2>&1 | log gpu_pallas.log ;;
    llvm) timeout ${T_LLVM:-200} python3 benchmarks/bench_gpu_peers.py --json $OUT/gpu_llvm.json \
              --skip flexjax,mjx,diffrax --pallas-batches ${LLVM_BATCHES:-1024,4096,16384,65536} \
              --pallas-blocks ${LLVM_BLOCKS:-llvm:64,llvm:128,llvmo2:64,llvm128:128} --pallas-dtypes ${LLVM_DTYPES:-float64,float32} \
              2>&1 | log gpu_llvm.log ;;
    expa_llvm) expa dot pso_llvm --kernel llvm ;;
    expa_windows) for W in ${EXPA_WINDOWS:-11 29 55}; do
                    SWARMS=${SWARMS_W:-64} expa dot pso_stages_w$W --kernel pallas-stages --windows $W
                  done ;;
    compile) timeout ${T_COMPILE:-100} python3 benchmarks/bench_compile.py --repeats 2 \
              --json $OUT/compile.json 2>&1 | log compile.log ;;
    configs) for c in ${SMOKE_CONFIGS:-$(ls configs | sed 's/.toml$//' | grep -v online)}; do
               ( t0=$(python3 -c "import time; print(time.time())")
                 XLA_PYTHON_CLIENT_PREALLOCATE=false timeout ${T_SMOKE:-150} python3 -m flexjax \
                   optimize --config $c --set ${SMOKE_SET:-optimizer.iterations=2} \
                   --out /tmp/smoke_$c --quiet --no-figures > /tmp/smoke_$c.log 2>&1
                 rc=$?
                 kernel=$(python3 -c "import json,sys; print(json.load(open(sys.argv[1]))['kernel'])" \
                   /tmp/smoke_$c/result.json 2>/dev/null)
                 echo "config $c rc=$rc wall_s=$(python3 -c "import time; print(f'{time.time() - $t0:.1f}')") kernel=$kernel \
$(grep -h '^flexjax:' /tmp/smoke_$c.log | tail -1 | cut -c1-160)" | tee -a $OUT/gpu.txt
                 # a failure's log tail in one file: the device tool returns only a few files
                 [ $rc = 0 ] || { echo "== $c"; grep -v -i warn /tmp/smoke_$c.log | tail -15; } \
                   >> $OUT/smoke_failures.txt
                 rm -rf /tmp/smoke_$c ) &
               while [ $(jobs -r | wc -l) -ge ${SMOKE_JOBS:-3} ]; do sleep 1; done
             done
             wait ;;
    optimize) for k in ${OPT_KERNELS:-scan pallas-stages pallas}; do
                for run in cold warm; do
                  cache=""; [ $run = warm ] && cache=$OUT/opt_cache_$k
                  [ $run = cold ] && rm -rf $OUT/opt_cache_$k
                  t0=$(python3 -c "import time; print(time.time())")
                  FLEXJAX_CACHE_DIR=$cache timeout ${T_OPT:-120} python3 -m flexjax optimize \
                    --set simulation.kernel=$k --out $OUT/opt_${k}_$run --quiet --no-figures \
                    > $OUT/opt_${k}_$run.log 2>&1
                  rc=$?
                  echo "optimize $k $run rc=$rc wall_s=$(python3 -c "import time; print(f'{time.time() - $t0:.1f}')")" \
                    | tee -a $OUT/gpu.txt
                  # the warm run reads the cache a cold run with caching wrote: fill it first
                  [ $run = cold ] && FLEXJAX_CACHE_DIR=$OUT/opt_cache_$k timeout ${T_OPT:-120} \
                    python3 -m flexjax optimize --set simulation.kernel=$k --out $OUT/opt_fill \
                    --quiet --no-figures > /dev/null 2>&1
                done
              done
              rm -rf $OUT/opt_cache_* $OUT/opt_fill ;;
  esac
done
echo "== end $(date +%T)" | tee -a $OUT/gpu.txt
