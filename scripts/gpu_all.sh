#!/usr/bin/env bash
# One lent-GPU call, most important first (each stage has its own time box; $OUT keeps what finished):
#  1. serve_bench sim + go1, bf16, batch 1;  2. demo_check touch + blind, 256 episodes, six tasks (parallel
#  processes sharing the GPU);  3. envs_mjx.bench at 1 / 64 / 1024 envs.
source scripts/gpu_setup.sh || exit 1
nvidia-smi --query-gpu=name,driver_version --format=csv,noheader
for c in go1 sim; do
  timeout ${SB_T:-170} python3 -m atvla_jax.serve_bench --config $c --device gpu --dtype bf16 --batch 1 --iters 150 \
    --json $OUT/serve_${c}_gpu_bf16.json 2>&1 | grep -v warp > $OUT/serve_${c}.log; tail -12 $OUT/serve_${c}.log
done
export XLA_PYTHON_CLIENT_PREALLOCATE=false
mkdir -p $OUT/logs
for task in stamp wipe_vase unscrew_lid unzip_bag pick_place open_drawer; do
  for mode in touch blind; do
    flag=""; [ $mode = blind ] && flag="--blind"
    ( timeout ${DC_T:-200} python3 -m envs_mjx.demo_check --task $task --episodes ${EPISODES:-256} --seed 0 $flag --json \
        > $OUT/logs/demo_${task}_${mode}.json 2> $OUT/logs/demo_${task}_${mode}.err ) &
  done
done
wait
cat $OUT/logs/demo_*.json > $OUT/demo_checks.jsonl; cat $OUT/demo_checks.jsonl
timeout ${BE_T:-110} python3 -m envs_mjx.bench --envs 1 64 1024 --iters 3 --json $OUT/bench_gpu.json > $OUT/bench.log 2>&1; tail -20 $OUT/bench.log
(cd $OUT && tail -n 2 logs/*.err > demo_errs.txt; rm -rf logs)
