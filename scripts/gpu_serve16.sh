#!/usr/bin/env bash
# One lent-GPU call for issue 16 (go1 fast stream <= 2.5 ms): every serving option timed on one H100, <= 9 min,
# 6 files in $OUT. Each stage is time-boxed; $OUT keeps what finished (the study writes its JSON after every variant).
#  1. fast_stream_study --variants serving: in one process, the fast stream with fori_loop + CUDA graphs incl. while
#     (the fastest settings of 2026-12-15) as baseline, then fused, int8, fused + int8, fewer Euler steps, and the
#     cuDNN attention (never run on a GPU since its mask fix); a short profile of each (FS_PROFILE calls);
#  2. serve_bench go1 bf16 batch 1 with the fastest variant of 1 at SB_STEPS Euler steps (default 5; 1 for a distilled
#     student) (the "after" table: slow, fast, apply, floors, peak memory);
#  3. serve_bench go1 bf16 batch 1 baseline with the same CUDA-graph flags (the "before" table, same card).
# Run with: run(command="bash scripts/gpu_serve16.sh", carry=[".whl"]).
source scripts/gpu_setup.sh || exit 1
GRAPHS="$CUDA_GRAPH_FLAGS"  # gpu_setup.sh
LOG=$OUT/serve16.log
nvidia-smi --query-gpu=name,driver_version --format=csv,noheader | tee $OUT/card.txt
[ "${FS_T:-230}" = 0 ] || timeout ${FS_T:-230} python3 -m atvla_jax.bench.fast_stream_study --config go1 --device gpu \
  --dtype bf16 --iters 100 --profile ${FS_PROFILE:-3} --variants serving --json $OUT/fast_stream_study_serving.json \
  2>&1 | grep -v warp >> $LOG; tail -16 $LOG
# the fastest variant with SB_STEPS Euler steps (default: the config's 5; 1 = the cost of a distilled 1-step student,
# train.distill, whose accuracy is measured on CPU: docs/performance.md)
[ -n "${SB_ARGS+x}" ] || SB_ARGS=$(python3 -c "import json, shlex, sys
r = json.load(open(sys.argv[1])); n = int(sys.argv[2]) or r['flow_steps']
rows = [x for x in r['rows'] if 'p50_ms' in x and x['euler_steps'] == n]
print(shlex.join(min(rows, key=lambda x: x['p50_ms'])['serve_bench_args']) if rows else 'NONE')" \
  $OUT/fast_stream_study_serving.json ${SB_STEPS:-0} 2>/dev/null || echo NONE)
[ "$SB_ARGS" != NONE ] || SB_ARGS="--fuse-expert --expert-weights int8 --xla-flags='$GRAPHS'"
echo "serve_bench go1 best args: $SB_ARGS" | tee $OUT/serve_best_args.txt
[ "${SB_T:-130}" = 0 ] || eval timeout ${SB_T:-130} python3 -m atvla_jax.serve_bench --config go1 --device gpu --dtype bf16 \
  --batch 1 --iters 100 $SB_ARGS --json $OUT/serve_best.json 2>&1 | grep -v warp >> $LOG; tail -8 $LOG
[ "${SB0_T:-130}" = 0 ] || timeout ${SB0_T:-130} python3 -m atvla_jax.serve_bench --config go1 --device gpu --dtype bf16 \
  --batch 1 --iters 100 --xla-flags="$GRAPHS" --json $OUT/serve_baseline.json 2>&1 | grep -v warp >> $LOG; tail -8 $LOG
