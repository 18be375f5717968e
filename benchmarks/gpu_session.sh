#!/usr/bin/env bash
# Every GPU figure of docs/benchmarks.md (issue 17) in one staged session, after
# warp-lang, mujoco and pytest were installed into /tmp/site (docs/benchmarks.md). Each part
# fits one device call (< 10 min); later parts run on the same warm machine:
#   PART=1 bash benchmarks/gpu_session.sh  # synthesis (room order 6, apartment), PGD fp32/tf32/bf16
#   PART=2 bash benchmarks/gpu_session.sh  # CUDA tests, trained-model precision check, CPU PGD, step
#   PART=3 bash benchmarks/gpu_session.sh  # paper-size training alone on the GPU: epoch times
#     (EPOCHS=80 TRAIN_BUDGET=300 by default; rerun to --resume; evaluates when finished);
#     STUDY_MODEL=CKPT adds the paper's grid on it (STUDY_SPLIT=uniform:12575: the paper's
#     sample count, off the training grid; STUDY_BATCH, STUDY_BUDGET; rerun to resume)
#   PART=9 bash benchmarks/gpu_session.sh  # the ninth session's call: PGD front end, tf32
#   PART=16 bash benchmarks/gpu_session.sh # the gridded image sum: CUDA tests, the field's
#     throughput (64 x 8 x 710 bins, ISM order 26 + residual), synthesis room order 6 and 26
#   PART=17 bash benchmarks/gpu_session.sh # integer-atomics grid kernel, MicSynth's batched
#     grid/field paths: CUDA tests, field throughput (both kernels, W = 5 and 7), synthesis,
#     then the paper-size `room` localizer trained on full-reverberation windows (the
#     shipped field: ISM order 26 + residual); TRAIN_BUDGET; STEP=B skips the tests and
#     benchmarks and resumes the training; when it has a model: evaluated on field and ISM
#     order-2 windows, the beta = 1, gamma = 2 attack through the field and the fast defense;
#     FIELD=tail:office EVAL_ROOM=office FIELD_SPACING=0.2 FIELD_RUN=tail_office: the same on
#     a polygon room's modelled tail
#   PART=18 STEP=1 bash benchmarks/gpu_session.sh; then PART=18 STEP=2 (a second call): the
#     paper's noise table (Table 2) on 12 575 samples on a paper-size `room` model trained in
#     call 1 (with the fixed-speaker cells of its three budgets), beside it on the same GPU
#     the paper-size localizer on office's tailed windows (PART=17's run, FIELD=tail:office,
#     TAIL_SPACING 0.25, TAIL_NORIENT 8), evaluated, attacked and defended in call 2;
#     everything also as $OUT/part18.tgz (a call returns at most 8 files); NO_TAIL=1 leaves
#     the tailed office out (STUDY_SPLIT=uniform:12575 for the paper's sample count)
#   PART=22 bash benchmarks/gpu_session.sh # the 'lean' gridded kernel (grid_kernels.lean_kernel):
#     the gridded sum's CUDA tests (every kernel), its ablation beside the shipped kernel's,
#     the field's throughput with each kernel at W = 5 and 7 (before PART=18 in one call)
#   bash benchmarks/gpu_session.sh         # all parts in one go (no per-call limit)
# Results: $OUT/NAME.txt per run (+ JSON), $OUT/summary-partN.md. SKIP="a b" leaves runs out.
# Dry run of every piece on the CPU with tiny sizes (minutes):
#   TINY=1 DEVICE=cpu PY=.venv/bin/python OUT=/tmp/gs bash benchmarks/gpu_session.sh
set -u
export PYTHONPATH=/tmp/site:$PWD${PYTHONPATH:+:$PYTHONPATH} PYTHONUNBUFFERED=1
OUT=${OUT:-out/gpu}
PY=${PY:-python3}
DEVICE=${DEVICE:-cuda}
PART=${PART:-all}
TINY=${TINY:-0}
SKIP=${SKIP:-}  # names of runs to leave out (e.g. SKIP=pgd when an earlier call made it)
RUNS=${RUNS:-/tmp/runs}
STUDY_MODEL=${STUDY_MODEL:-}  # a paper-size checkpoint: also run the paper-scale grid (part 3)
STUDY_SPLIT=${STUDY_SPLIT:-test}  # its samples: the model's test split, or uniform:12575 (the paper's count)
STUDY_BATCH=${STUDY_BATCH:-1024}
STUDY_OUT=${STUDY_OUT:-study}  # its directory under $RUNS (resumable)
if [ "$TINY" = 1 ]; then  # every piece, tiny: the CPU dry run
  N=16 PGD_BATCH=8 CHECK_IT=2 SYN_BATCH=2 SYN_NBATCH=1 SYN_ORDER=1 APT_BATCH=2 CPU_N=8
  CPU_BATCH=8 PC_ARGS=(--max-samples 4 --iterations 2 --order 1 --betas 1 --gammas 2)
  TRAIN_ARGS=(--size small --spacing 0.5 --norient 2 --order 1 --epochs 2 --batch 8)
  STEP_ARGS=(--steps 1 --cpu-steps 1 --batch 4) GRID_ARGS=(--max-samples 4 --iterations 1 --order 1)
  STUDY_BUDGET=${STUDY_BUDGET:-60}  # a few cells, then exit 75 (rerun resumes)
  LOCALIZER=small  # bf16 on a CPU without bf16 units: the paper size takes minutes a child
  T=4  # timeouts x4: the CPU is slow
else
  N=12575 PGD_BATCH=4096 CHECK_IT=5 SYN_BATCH=512 SYN_NBATCH=5 SYN_ORDER=6 APT_BATCH=64
  CPU_N=64 CPU_BATCH=64 PC_ARGS=(--iterations 100)
  TRAIN_ARGS=(--size paper --spacing 0.1 --norient 16 --order 2 --epochs ${EPOCHS:-80} --lr-decay cosine)
  STEP_ARGS=(--steps 20 --cpu-steps 1) GRID_ARGS=()
  LOCALIZER=paper STUDY_BUDGET=${STUDY_BUDGET:-500}
  T=1
fi
mkdir -p "$OUT" "$RUNS"
SUMMARY="$OUT/summary-part$PART.md"
: >"$SUMMARY"
{ nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv 2>/dev/null || echo "no nvidia-smi"
  "$PY" -c "import torch, warp; print('torch', torch.__version__, 'warp', warp.__version__)"
  git rev-parse --short HEAD 2>/dev/null; } | tee "$OUT/gpu.txt" >>"$SUMMARY"
run() {  # run NAME SECONDS CMD...: one benchmark, its output in $OUT/NAME.txt
  local name=$1 secs=$(($2 * T)); shift 2
  case " $SKIP " in *" $name "*) echo "=== $name: skipped (SKIP)"; return ;; esac
  echo "=== $name: $*" | tee "$OUT/$name.txt"
  local t0=$SECONDS
  timeout "$secs" "$@" 2>&1 | grep --line-buffered -v "^Module \|took .* ms" | tee -a "$OUT/$name.txt"
  local rc=${PIPESTATUS[0]}
  echo "=== $name: exit $rc after $((SECONDS - t0)) s (limit $secs s)" | tee -a "$OUT/$name.txt"
  { echo; echo "## $name (exit $rc, $((SECONDS - t0)) s)"; echo; echo '```'
    grep -v "^# done\|^===" "$OUT/$name.txt" | tail -n 40; echo '```'; } >>"$SUMMARY"
}
part() { [ "$PART" = all ] || [ "$PART" = "$1" ]; }

if part 9; then
  # the ninth session's one call (docs/benchmarks.md): PGD on the spectral front end and the
  # torch shoebox transfer against the direct path, the trained-model precision check at
  # tf32 and bf16, the CUDA tests, the Warp transfer's cost, a short synthesis figure
  run pgd 300 "$PY" -P benchmarks/attack.py --device "$DEVICE" --n "$N" --batch "$PGD_BATCH" \
    --modes fixed,optimized --precision fp32:direct,fp32,tf32,bf16 \
    --check-iterations "$CHECK_IT" --reps 2 --localizer "$LOCALIZER" --out "$OUT/pgd.json"
  run precision_check 150 "$PY" -P benchmarks/precision_check.py \
    --model assets/models/room_small.pt --room room --device "$DEVICE" --precision "${PC_PRECISION:-tf32}" \
    "${PC_ARGS[@]}" --out "$RUNS/precision_check"
  run tests 100 "$PY" -m pytest -q -p no:cacheprovider tests/acoustics/test_synth_cuda.py \
    tests/attacks/test_defend_cuda.py tests/attacks/test_localizer_train.py \
    tests/attacks/test_attack_precision.py tests/acoustics/test_shoebox_torch.py \
    tests/attacks/test_frontend.py -k "cuda or CUDA"
  run pgd_warp 80 "$PY" -P benchmarks/attack.py --device "$DEVICE" --n "$N" \
    --batch "$PGD_BATCH" --modes optimized --transfer ism-warp --precision fp32 --reps 1 \
    --localizer "$LOCALIZER" --out "$OUT/pgd_warp.json"
  run synth_room 40 "$PY" -P benchmarks/acoustics.py --device "$DEVICE" --batch "$SYN_BATCH" \
    --nbatch 2 --order "$SYN_ORDER" --no-pra --out "$OUT/synth_room.json"
fi
if part 16; then
  # the gridded image sum (acoustics.grid_ism): its CUDA tests beside the older ones, the
  # neural field's throughput against the direct sum it replaces, synthesis with both
  run tests 150 "$PY" -m pytest -q -p no:cacheprovider tests/acoustics/test_grid_ism.py \
    tests/acoustics/test_synth_cuda.py tests/acoustics/test_shoebox_torch.py \
    tests/attacks/test_defend_cuda.py tests/attacks/test_localizer_train.py -k "cuda or CUDA"
  run naf_throughput 150 "$PY" -P -m benchmarks.naf throughput --field assets/naf/room.pt \
    --device "$DEVICE" --batch "${NAF_BATCH:-2048}" --chunk "${NAF_CHUNK:-128}" --reps 2 \
    --direct-batch 2 --ism-orders 6
  run synth_room 90 "$PY" -P benchmarks/acoustics.py --device "$DEVICE" --batch "$SYN_BATCH" \
    --nbatch "$SYN_NBATCH" --order "$SYN_ORDER" --no-pra --out "$OUT/synth_room.json"
  run synth_room26 90 "$PY" -P benchmarks/acoustics.py --device "$DEVICE" --batch "$SYN_BATCH" \
    --nbatch 2 --order 26 --no-pra --few-rows --out "$OUT/synth_room26.json"
fi
if part 22; then
  run tests22 200 "$PY" -m pytest -q -p no:cacheprovider tests/acoustics/test_grid_ism.py \
    tests/acoustics/test_synth_paths.py -k "cuda or CUDA or lean"
  run grid_ablate22 150 "$PY" -P benchmarks/grid_ablate.py --device "$DEVICE" --batch 64 --order 26
  run naf_throughput22 200 "$PY" -P -m benchmarks.naf throughput --field assets/naf/room.pt \
    --device "$DEVICE" --batch "${FIELD_BATCH:-2048}" --chunk 128 --reps 2 --no-direct \
    --ism-batch 1 --widths 5
fi
if part 1; then
  # dataset synthesis: room (shoebox kernel) at order 6, apartment (polygon: CPU image trees)
  run synth_room 75 "$PY" -P benchmarks/acoustics.py --device "$DEVICE" --batch "$SYN_BATCH" \
    --nbatch "$SYN_NBATCH" --order "$SYN_ORDER" --no-pra --out "$OUT/synth_room.json"
  run synth_apartment 90 "$PY" -P benchmarks/acoustics.py --room apartment --device "$DEVICE" \
    --batch "$APT_BATCH" --nbatch 2 --order "$SYN_ORDER" --no-pra --out "$OUT/synth_apartment.json"
  # one PGD iteration over 12 575 samples, paper localizer: fp32 / tf32 / bf16 side by side with
  # peak memory, and a 5-iteration accuracy check of each against fp32 (same seed)
  run pgd 330 "$PY" -P benchmarks/attack.py --device "$DEVICE" --n "$N" --batch "$PGD_BATCH" \
    --modes fixed,optimized --precision fp32,tf32,bf16 --check-iterations "$CHECK_IT" --reps 2 \
    --localizer "$LOCALIZER" --out "$OUT/pgd.json"
fi
if part 2; then
  run tests 100 "$PY" -m pytest -q -p no:cacheprovider tests/acoustics/test_synth_cuda.py \
    tests/attacks/test_defend_cuda.py tests/attacks/test_localizer_train.py \
    tests/attacks/test_attack_precision.py -k "cuda or CUDA"
  # the same grid at fp32 and bf16 on a trained (shipped) localizer, 100 iterations, --defend
  run precision_check 220 "$PY" -P benchmarks/precision_check.py \
    --model assets/models/room_small.pt --room room --device "$DEVICE" --precision bf16 \
    "${PC_ARGS[@]}" --out "$RUNS/precision_check"
  # the CPU figure beside the GPU's (this host's CPU; scaled to 12 575 samples)
  run pgd_cpu 90 "$PY" -P benchmarks/attack.py --device cpu --n "$CPU_N" --batch "$CPU_BATCH" \
    --modes fixed,optimized --precision fp32 --reps 1 --localizer "$LOCALIZER" \
    --out "$OUT/pgd_cpu.json"
  run localizer 40 "$PY" -P benchmarks/localizer_step.py "${STEP_ARGS[@]}"
fi
if part 3; then
  # the paper-size `room` localizer alone on the GPU: seconds per epoch (log.csv epoch_s)
  d="$RUNS/paper_alone"
  resume=(); [ -f "$d/checkpoint.pt" ] && resume=(--resume)
  run train_paper $((${TRAIN_BUDGET:-300} + 120)) "$PY" -m dronesim train --room room "${TRAIN_ARGS[@]}" --device "$DEVICE" \
    --time-budget $((${TRAIN_BUDGET:-300} * T)) --checkpoint-every ${CKPT_EVERY:-10} --out "$d" "${resume[@]}"
  if [ -f "$d/model.pt" ]; then  # finished: its test split
    run eval_paper 60 "$PY" -m dronesim evaluate --model "$d/model.pt" --room room \
      --device "$DEVICE" --out "$d/eval" --force
    cp "$d/eval/summary.json" "$OUT/eval_paper.json" 2>/dev/null
    cp "$d/report.json" "$OUT/train_paper_report.json" 2>/dev/null
  fi
  [ -f "$d/log.csv" ] && { cp "$d/log.csv" "$OUT/train_paper_log.csv"
    { echo; echo "train_paper log.csv:"; echo '```'; cat "$d/log.csv"; echo '```'; } >>"$SUMMARY"; }
  # the paper's study on a paper-size model, resumable across calls (exit 75: rerun)
  if [ -n "$STUDY_MODEL" ]; then
    run study 540 "$PY" -m dronesim attack-grid --model "$STUDY_MODEL" --room room \
      --device "$DEVICE" --defend --noise-table --precision bf16 --batch-size "$STUDY_BATCH" \
      --split "$STUDY_SPLIT" --time-budget "$STUDY_BUDGET" --compare-paper "${GRID_ARGS[@]}" \
      --out "$RUNS/$STUDY_OUT"
    cp "$RUNS/$STUDY_OUT/"{grid.md,grid.csv,paper_compare.md,status.json,inputs.json} "$OUT/" 2>/dev/null
  fi
fi
if part 17; then
  if [ "${STEP:-A}" = A ]; then
    run tests17 240 "$PY" -m pytest -q -p no:cacheprovider tests/acoustics/test_grid_ism.py \
      tests/acoustics/test_synth_paths.py tests/acoustics/test_synth_cuda.py
    run naf_throughput17 240 "$PY" -P -m benchmarks.naf throughput --field assets/naf/room.pt \
      --device "$DEVICE" --batch "${FIELD_BATCH:-2048}" --chunk 128 --reps 2 --no-direct \
      --ism-batch 1 --widths 5
    run synth17 150 "$PY" -P benchmarks/acoustics.py --device "$DEVICE" --batch "$SYN_BATCH" \
      --nbatch "$SYN_NBATCH" --order "$SYN_ORDER" --no-pra --few-rows
  fi
  FIELD=${FIELD:-naf:assets/naf/room.pt}  # or tail:office, tail:apartment (acoustics/tail.py)
  EVAL_ROOM=${EVAL_ROOM:-room}  # the plain room of its ISM evaluation
  d="$RUNS/${FIELD_RUN:-field_paper}"
  resume=(); [ -f "$d/checkpoint.pt" ] && resume=(--resume)
  FIELD_TRAIN=(--size paper --spacing "${FIELD_SPACING:-0.1}" --norient "${FIELD_NORIENT:-16}" --order 2 \
    --epochs "${EPOCHS:-80}" --lr-decay cosine)
  [ "$TINY" = 1 ] && FIELD_TRAIN=(--size small --spacing 1.2 --norient 2 --order 1 --epochs 2 \
    --batch 8)
  # every pose's transfers kept on the GPU (complex64: 3.1 MB a pose, 33 GB for 10 768)
  DRONESIM_SYNTH_CACHE_GB=${FIELD_CACHE_GB:-40} run train_field $((${TRAIN_BUDGET:-280} + 120)) \
    "$PY" -m dronesim train --room "$FIELD" "${FIELD_TRAIN[@]}" --device "$DEVICE" \
    --time-budget $((${TRAIN_BUDGET:-280} * T)) --checkpoint-every 5 --out "$d" "${resume[@]}"
  [ -f "$d/log.csv" ] && cp "$d/log.csv" "$OUT/train_field_log.csv"
  cp "$d/report.json" "$OUT/train_field_report.json" 2>/dev/null
  if [ -f "$d/model.pt" ] && [ "${STEP:-A}" = B ]; then
    for acx in field ism; do
      room=$FIELD; [ $acx = ism ] && room=$EVAL_ROOM
      run "eval_field_on_$acx" 120 "$PY" -m dronesim evaluate --model "$d/model.pt" --room "$room" \
        --device "$DEVICE" --out "$d/eval_$acx" --force
      cp "$d/eval_$acx/summary.json" "$OUT/eval_field_on_$acx.json" 2>/dev/null
    done
    run attack_field 240 "$PY" -m dronesim attack --model "$d/model.pt" --room "$FIELD" \
      --beta 1 --gamma 2 --iterations "${ATTACK_IT:-50}" --max-samples "${ATTACK_N:-0}" \
      --device "$DEVICE" --out "$d/attack" --force
    run defend_field 240 "$PY" -m dronesim defend --attack "$d/attack" --method fast \
      --device "$DEVICE" --out "$d/defend" --force
    cp "$d/attack/summary.json" "$OUT/attack_field.json" 2>/dev/null
    cp "$d/defend/summary.json" "$OUT/defend_field.json" 2>/dev/null
  fi
fi
if [ "$PART" = 18 ]; then
  # two processes on the one GPU: the tailed office run in the background, the study here
  CALL_S=${CALL_S:-560}  # this call's end, seconds after the script started
  STEP18=${STEP:-1}
  # the gridded image sum's stages, timed alone on the GPU before anything shares it
  [ "$STEP18" = 1 ] && [ "$TINY" != 1 ] && run grid_ablate 150 "$PY" -P benchmarks/grid_ablate.py \
    --device "$DEVICE" --batch 64 --order 26
  tail_step=B0; [ "$STEP18" = 2 ] && tail_step=B
  # call 1 trains (its window cache is in memory: a resumed run would synthesize every pose
  # again), call 2 evaluates, attacks and defends the model call 1 left
  tail_skip=; [ "$STEP18" = 2 ] && tail_skip=train_field
  [ "${NO_TAIL:-0}" = 1 ] || ( FIELD=tail:office EVAL_ROOM=office FIELD_SPACING=${TAIL_SPACING:-0.25} \
    FIELD_NORIENT=${TAIL_NORIENT:-8} FIELD_RUN=tail_office EPOCHS=${TAIL_EPOCHS:-100} \
    TRAIN_BUDGET=${TAIL_BUDGET:-430} ATTACK_N=${ATTACK_N:-256} PART=17 STEP=$tail_step \
    SKIP="$tail_skip" OUT="$OUT/tail" bash "$0" >"$OUT/tail.log" 2>&1 ) &
  tail_pid=$!
  d="$RUNS/paper_alone"
  if [ ! -f "$d/model.pt" ]; then
    resume=(); [ -f "$d/checkpoint.pt" ] && resume=(--resume)
    run train_paper $((${TRAIN_BUDGET:-280} + 120)) "$PY" -m dronesim train --room room \
      "${TRAIN_ARGS[@]}" --device "$DEVICE" --time-budget $((${TRAIN_BUDGET:-280} * T)) \
      --checkpoint-every ${CKPT_EVERY:-10} --out "$d" "${resume[@]}"
    [ -f "$d/log.csv" ] && cp "$d/log.csv" "$OUT/train_paper_log.csv"
    [ -f "$d/model.pt" ] && run eval_paper 60 "$PY" -m dronesim evaluate --model "$d/model.pt" \
      --room room --device "$DEVICE" --out "$d/eval" --force
  fi
  budget=$((CALL_S * T - SECONDS))
  if [ -f "$d/model.pt" ] && [ "$budget" -gt 30 ]; then
    # Table 2's three budgets without noise (their warm starts), then its 15 noise cells
    run study_noise $((budget + 60)) "$PY" -m dronesim attack-grid --model "$d/model.pt" \
      --room room --device "$DEVICE" --defend --noise-table --precision bf16 \
      --batch-size "$STUDY_BATCH" --split "$STUDY_SPLIT" --time-budget "$budget" \
      --locations fixed --betas "${NOISE_BETAS:-0.1,0.5,1}" --gammas "${NOISE_GAMMAS:-0.25,0.5,2}" \
      --compare-paper "${GRID_ARGS[@]}" --out "$RUNS/study_noise"
  fi
  [ "${NO_TAIL:-0}" = 1 ] || wait "$tail_pid"
  if [ "$STEP18" = 2 ] && [ "$TINY" != 1 ] && command -v ncu >/dev/null && [ $((CALL_S - SECONDS)) -gt 60 ]; then
    # the shipped kernel's hardware counters (one launch), where the machine allows them
    run grid_ncu 90 ncu --clock-control none -k regex:cuda_kernel_forward -c 1 --section SpeedOfLight \
      --section WarpStateStats --section MemoryWorkloadAnalysis "$PY" -P benchmarks/grid_ablate.py \
      --device "$DEVICE" --batch 16 --order 26 --reps 1 --only lean
  fi
  mkdir -p "$OUT/pack"
  cp "$OUT"/*.txt "$OUT/pack/" 2>/dev/null
  cp -r "$RUNS/study_noise" "$OUT/pack/" 2>/dev/null
  rm -rf "$OUT/pack/study_noise/runs"
  cp "$d/log.csv" "$OUT/pack/train_paper_log.csv" 2>/dev/null
  cp "$d/eval/summary.json" "$OUT/pack/eval_paper.json" 2>/dev/null
  cp "$RUNS/tail_office/log.csv" "$OUT/pack/train_tail_log.csv" 2>/dev/null
  cp "$RUNS/tail_office/report.json" "$OUT/pack/train_tail_report.json" 2>/dev/null
  tar czf "$OUT/part18.tgz" -C "$OUT" --exclude=part18.tgz . 2>/dev/null
fi
echo "wrote $SUMMARY"
