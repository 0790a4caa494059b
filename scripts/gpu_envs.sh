#!/usr/bin/env bash
# One lent-GPU call: demo_check (touch + blind, 256 episodes) for all six tasks in parallel processes,
# then envs_mjx.bench at 1 / 64 / 1024 envs. Results land in $OUT (demo_checks.jsonl, bench_gpu.json, logs).
source scripts/gpu_setup.sh || exit 1
export XLA_PYTHON_CLIENT_PREALLOCATE=false
EPISODES=${EPISODES:-256}
mkdir -p $OUT/logs
for task in stamp wipe_vase unscrew_lid unzip_bag pick_place open_drawer; do
  for mode in touch blind; do
    flag=""; [ $mode = blind ] && flag="--blind"
    ( python3 -m envs_mjx.demo_check --task $task --episodes $EPISODES --seed 0 $flag --json \
        > $OUT/logs/demo_${task}_${mode}.json 2> $OUT/logs/demo_${task}_${mode}.err ) &
  done
done
wait
cat $OUT/logs/demo_*.json > $OUT/demo_checks.jsonl
python3 -m envs_mjx.bench --envs 1 64 1024 --json $OUT/bench_gpu.json 2>&1 | tail -30
tail -n 3 $OUT/logs/*.err | head -80
cat $OUT/demo_checks.jsonl
cd $OUT && tar czf logs.tgz logs && rm -rf logs
