#!/usr/bin/env bash
# One lent-GPU call for the model and sim figures (each stage time-boxed; $OUT keeps what finished):
#  1. fast_stream_study go1 (timed fast-stream variants, issue 3);  1b. 1-GPU train-step throughput (issue 5);
#  2. envs_mjx.bench at 1 / 64 / 1024 / 4096
#  envs on BENCH_TASKS (issue 2);  3. serve_bench go1 with the fastest study variant's settings (floors, peak memory).
source scripts/gpu_setup.sh || exit 1
nvidia-smi --query-gpu=name,driver_version --format=csv,noheader | tee $OUT/card.txt
[ "${FS_T:-300}" = 0 ] || timeout ${FS_T:-300} python3 -m atvla_jax.bench.fast_stream_study --config go1 --device gpu --dtype bf16 --iters 100 --profile ${FS_PROFILE:-10} \
  --json $OUT/fast_stream_study_go1.json 2>&1 | grep -v warp > $OUT/fast_stream_study.log; tail -12 $OUT/fast_stream_study.log
[ "${SC_T:-100}" = 0 ] || timeout ${SC_T:-100} python3 -m train.scaling --devices 1 --global-batch 128 --per-device-batch 128 \
  --steps 50 --config sim --json $OUT/scaling_1gpu.json 2>&1 | grep -v -i warp > $OUT/scaling.log; tail -6 $OUT/scaling.log
[ "${BE_T:-180}" = 0 ] || timeout ${BE_T:-180} python3 -m envs_mjx.bench --task ${BENCH_TASKS:-stamp unzip_bag} --envs 1 64 1024 4096 --iters 5 \
  --json $OUT/bench_gpu.json > $OUT/bench.log 2>&1; grep -v -i warp $OUT/bench.log | tail -12
# serve_bench runs the fastest same-shape study variant's settings unless SB_ARGS names others
[ -n "${SB_ARGS+x}" ] || SB_ARGS=$(python3 -c "import json, shlex, sys; from atvla_jax.bench.fast_stream_study import best_serve_bench_args as b
print(shlex.join(b(json.load(open(sys.argv[1])))))" $OUT/fast_stream_study_go1.json 2>/dev/null)
echo "serve_bench go1 args: $SB_ARGS" | tee $OUT/serve_go1_args.txt
[ "${SB_T:-150}" = 0 ] || eval timeout ${SB_T:-150} python3 -m atvla_jax.serve_bench --config go1 --device gpu --dtype bf16 \
  --batch 1 --iters 100 $SB_ARGS --json $OUT/serve_go1_gpu_bf16.json 2>&1 | grep -v warp > $OUT/serve_go1.log; tail -8 $OUT/serve_go1.log 2>/dev/null
