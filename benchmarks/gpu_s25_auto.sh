#!/usr/bin/env bash
# Session 25 device call: simulation.windows = "auto" on a GPU. The default `flexjax optimize`
# (fast_a, "auto" kernel and windows; cold: the compile cache off, no figures) and the same with
# one window, each timed whole and its
# result.json's kernel, windows, compile and run times and optimum written to $OUT/optimize.txt;
# then bench_gpu.py's fast_a time per iteration at swarms SWARMS for each window count of
# WINDOWS (fresh compiles, 10 iterations), into $OUT/per_iteration.json and .log.
# Usage (device machine, repo root, .whl/ carried): bash benchmarks/gpu_s25_auto.sh
set -u
source benchmarks/gpu_env.sh
for w in auto 1; do
  t0=$(date +%s.%N)
  FLEXJAX_CACHE_DIR= timeout ${T_OPT:-150} python3 -m flexjax optimize --out /tmp/opt_$w \
    --quiet --no-figures --set simulation.windows=$w > /tmp/opt_$w.log 2>&1
  rc=$?
  t1=$(date +%s.%N)
  python3 - "$w" "$rc" "$t0" "$t1" <<'PY' | tee -a $OUT/optimize.txt
import json, sys
w, rc, t0, t1 = sys.argv[1], int(sys.argv[2]), float(sys.argv[3]), float(sys.argv[4])
try:
    r = json.load(open(f"/tmp/opt_{w}/result.json"))
except OSError:
    print(f"windows={w}: rc {rc}, no result.json; log tail:", open(f"/tmp/opt_{w}.log").read()[-600:])
    raise SystemExit
t = r["trajectories"]
e = {k: v.get("residual_vibration_energy") for k, v in t.items() if isinstance(v, dict)}
print(json.dumps({"set_windows": w, "rc": rc, "command_wall_s": round(t1 - t0, 2),
                  "kernel": r.get("kernel"), "windows": r.get("windows"),
                  "wall_time_s": r.get("wall_time_s"), "compile_time_s": r.get("compile_time_s"),
                  "E_vib": e}))
PY
done
timeout ${T_FLAT:-300} python3 benchmarks/bench_gpu.py --skip-throughput --skip-shipped \
  --expa-dts "" --swarms ${SWARMS:-64,256} --windows ${WINDOWS:-9,7,1} --kernel pallas-stages \
  --json $OUT/per_iteration.json 2>&1 | grep --line-buffered -v -i warn | tee $OUT/per_iteration.log
