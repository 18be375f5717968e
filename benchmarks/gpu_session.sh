#!/usr/bin/env bash
# Every GPU figure of docs/benchmarks.md in one device call (after ../shared/device/stage.sh
# installed warp-lang, mujoco and pytest into /tmp/site):
#   bash benchmarks/gpu_session.sh     # writes logs and JSON under $OUT
set -u
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1
OUT=${OUT:-out/gpu}
mkdir -p "$OUT"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$OUT/gpu.txt"
python3 -c "import torch, warp; print('torch', torch.__version__, 'warp', warp.__version__)" | tee -a "$OUT/gpu.txt"
SKIP=${SKIP:-}  # names of runs to leave out (e.g. SKIP=attack when an earlier call made it)
run() {  # run NAME SECONDS CMD...: one benchmark, its output in $OUT/NAME.txt
  local name=$1 secs=$2; shift 2
  case " $SKIP " in *" $name "*) echo "=== $name: skipped (SKIP)"; return ;; esac
  echo "=== $name: $*" | tee "$OUT/$name.txt"
  timeout "$secs" "$@" 2>&1 | grep -v "^Module \|took .* ms" | tee -a "$OUT/$name.txt"
}
run tests 100 python3 -m pytest -q -p no:cacheprovider tests/test_synth_cuda.py tests/test_defend_cuda.py \
  tests/test_localizer_train.py -k "cuda or CUDA"
run acoustics 75 python3 -P benchmarks/acoustics.py --device cuda --batch 512 --nbatch 5 --no-pra \
  --out "$OUT/acoustics.json"
run attack 140 python3 -P benchmarks/attack.py --device cuda --n 12575 --batch 1024,4096 \
  --modes fixed,optimized --reps 2
run localizer 40 python3 -P benchmarks/localizer_step.py --steps 20 --cpu-steps 1
