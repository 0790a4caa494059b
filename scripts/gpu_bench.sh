#!/usr/bin/env bash
# One lent-GPU call for envs_mjx throughput (issue 2): two tasks at 1 / 64 / 1024 / 4096 envs, then the
# other four at 1024 envs (their first-jit time and one large-batch row); last, the Pallas kernels' tilings at
# go1 shapes (atvla_jax.bench.kernel_bench, issue 3). Each part is time-boxed; bench writes its JSON after every task.
source scripts/gpu_setup.sh || exit 1
nvidia-smi --query-gpu=name,driver_version --format=csv,noheader | tee $OUT/card.txt
[ "${BE_T1:-300}" = 0 ] || timeout ${BE_T1:-300} python3 -m envs_mjx.bench --task ${BENCH_TASKS1:-stamp unzip_bag} --envs 1 64 1024 4096 --iters 5 \
  --json $OUT/bench_gpu.json > $OUT/bench.log 2>&1; grep -v -i warp $OUT/bench.log | tail -14
[ "${BE_T2:-180}" = 0 ] || timeout ${BE_T2:-180} python3 -m envs_mjx.bench --task ${BENCH_TASKS2:-pick_place wipe_vase unscrew_lid open_drawer} \
  --envs 1024 --iters 5 --json $OUT/bench_gpu_1024.json > $OUT/bench_1024.log 2>&1; grep -v -i warp $OUT/bench_1024.log | tail -10
[ "${KB_T:-90}" = 0 ] || timeout ${KB_T:-90} python3 -m atvla_jax.bench.kernel_bench --config go1 --device gpu --dtype bf16 \
  --json $OUT/kernel_bench_go1.json 2>&1 | grep -v -i warp > $OUT/kernel_bench.log; tail -40 $OUT/kernel_bench.log
