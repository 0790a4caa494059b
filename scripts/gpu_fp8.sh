#!/usr/bin/env bash
# Issue 16: the slow stream's dense layers as FP8 GEMMs (Compute(slow_gemm="fp8"), atvla_jax/fp8.py) on one H100, in
# ONE lent-GPU call (<= 9 min; carry: [".whl"]). Every stage is time-boxed; $OUT keeps what finished.
#  1. whether XLA emitted FP8 GEMMs: go1's slow stream (bf16, head-major cache; fp8, fp8_static, native) compiled
#     from abstract params, the custom calls of its optimized HLO counted (`__cublas$lt$matmul$f8`) with the Triton
#     GEMM fusions whose dot reads e4m3 operands (`triton_f8_gemms`): 192 FP8 GEMMs in all if every dense layer of
#     the 24 ViT + 24 backbone blocks is one, 4 each (H200, 2026-12-24: 96 + 96) -> hlo_fp8.json, the FP8 programs'
#     optimized HLO -> slow_fp8_bounded.hlo.txt.gz, slow_fp8_static.hlo.txt.gz, slow_fp8.hlo.txt.gz;
#  2. at the same time (nothing is timed yet): the action error of "bf16 slow fp8", "bf16 slow cudnn + fp8" and their
#     "fp8 static" and "fp8 bounded" twins (Compute(slow_gemm="fp8_static" | "fp8_bounded")) against the f32 and bf16 references on the same noise,
#     go1 at random weights (atvla_jax.bench.serving_accuracy) and the shipped sim checkpoint MODEL
#     (train.serving_accuracy) -> acc_go1.json, acc_sim_small.json;
#  3. then, on the idle card: serve_bench go1 bf16 b1 with the slow-attention rows' flags (1 Euler step, head-major,
#     CUDA graphs) and --profile 3 (GEMM ms), for each GEMM:ATTENTION of SERVE (default "native:cudnn fp8_static:cudnn
#     fp8:cudnn native:einsum"), one after the other; a run that would start with less than SB_MIN s of BUDGET left is
#     skipped (logged) -> sb_<gemm>_<attention>.json.
# ACC ("go1 sim_small"; "" skips 2), SERVE ("" skips 3), BUDGET (530 s from the start), HLO_T / ACC_T / SB_T (the
# stages' time boxes). $OUT holds 6 files (a call brings back 8): log.txt (every stage's lines), hlo_fp8.json,
# the three HLO files, and bundle.tgz (the JSONs and logs of stages 2 and 3, made in WORK and re-packed after each
# stage, so a call cut by its time box still brings back what finished).
set -uo pipefail
T0=$(date +%s)
source scripts/gpu_setup.sh || exit 1
MODEL="${MODEL:-checkpoints/vanilla_sim_small}"; BUDGET="${BUDGET:-530}"; LOG="$OUT/log.txt"
WORK="${WORK:-runs/gpu_fp8_work}"; rm -rf "$WORK"; mkdir -p "$WORK"  # a fresh WORK: a warm machine keeps runs/, and
# bundle.tgz must hold this call's files only
bundle() { tar -czf "$OUT/bundle.tgz" -C "$WORK" . ; }
nvidia-smi --query-gpu=name,driver_version --format=csv,noheader | tee "$LOG"
left() { echo $(( BUDGET - ($(date +%s) - T0) )); }
export XLA_PYTHON_CLIENT_PREALLOCATE=false  # stages 1 and 2 share the GPU (stage 3 runs alone)

timeout "${HLO_T:-150}" python3 - "$OUT" > "$WORK/hlo.log" 2>&1 <<'PY' &
import collections, gzip, json, re, sys, time
import jax, jax.numpy as jnp
from atvla_jax import config, observations, policy
from atvla_jax.bench.timing import random_obs
from atvla_jax.serving_params import serving_params

out, cfg, counts = sys.argv[1], config.get("go1"), {}
obs = observations.select_slow(random_obs(cfg, 1, 0))
for gemm in ("fp8_bounded", "fp8_static", "fp8", "native"):
    t0 = time.perf_counter()
    compute = config.Compute(dtype="bfloat16", euler_steps=1, cache_layout="head_major", slow_gemm=gemm)
    params = jax.eval_shape(lambda k: serving_params(policy.cast_params(policy.init(k, cfg), jnp.bfloat16), compute),
                            jax.random.key(0))  # shapes and dtypes only: nothing drawn, nothing on the card
    text = policy.slow_stream_jit.lower(params, obs, cfg=cfg, compute=compute).compile().as_text()
    counts[gemm] = dict(collections.Counter(re.findall(r'custom_call_target="([^"]+)"', text)),
                        triton_gemm_fusions=len(re.findall(r'"kind":"__triton(?:_nested)?_gemm', text)),
                        # Triton GEMM fusions whose dot reads e4m3 operands: FP8 GEMMs that are not cuBLASLt calls
                        triton_f8_gemms=len(re.findall(r'^%gemm_fusion\S*_computation \([^)]*f8e4m3fn', text, re.M)),
                        compile_s=time.perf_counter() - t0)
    print(gemm, counts[gemm], flush=True)
    json.dump({"device": jax.devices()[0].device_kind, "jax": jax.__version__, "counts": counts},
              open(f"{out}/hlo_fp8.json", "w"), indent=1)  # after each program: the fp8 count survives a timeout
    if gemm != "native":
        with gzip.open(f"{out}/slow_{gemm}.hlo.txt.gz", "wt") as fh:
            fh.write(text)
PY
ACC="${ACC-go1 sim_small}"; OPTS=("bf16 slow fp8" "bf16 slow cudnn + fp8" "bf16 slow fp8 static" "bf16 slow cudnn + fp8 static"
  "bf16 slow fp8 bounded" "bf16 slow cudnn + fp8 bounded")
[[ " $ACC " != *" go1 "* ]] || timeout "${ACC_T:-240}" python3 -m atvla_jax.bench.serving_accuracy --config go1 \
  --device gpu --obs 16 --batch 8 --options "${OPTS[@]}" --json "$WORK/acc_go1.json" > "$WORK/acc_go1.log" 2>&1 &
[[ " $ACC " != *" sim_small "* ]] || timeout "${ACC_T:-240}" python3 -m train.serving_accuracy --model "$MODEL" \
  --obs 256 --batch 32 --options "${OPTS[@]}" --json "$WORK/acc_sim_small.json" > "$WORK/acc_sim_small.log" 2>&1 &
wait
for f in "$WORK"/hlo.log "$WORK"/acc_*.log; do
  echo "== $f"; grep -v "warp\|Failed to import" "$f" | tail -8
done >> "$LOG"
echo "stages 1-2: $(( $(date +%s) - T0 )) s" >> "$LOG"; bundle

unset XLA_PYTHON_CLIENT_PREALLOCATE  # timed alone, with JAX's default allocator
for v in ${SERVE-native:cudnn fp8_static:cudnn fp8:cudnn native:einsum}; do
  g=${v%%:*}; a=${v#*:}; t=$(left)
  (( t >= ${SB_MIN:-90} )) || { echo "skipped serve_bench $g $a: $t s of the budget left" >> "$LOG"; continue; }
  (( t <= ${SB_T:-150} )) || t=${SB_T:-150}
  timeout "$t" python3 -m atvla_jax.serve_bench --config go1 --device gpu --dtype bf16 --batch 1 --iters 100 \
    --euler-steps 1 --cache-layout head_major --xla-flags="$CUDA_GRAPH_FLAGS" --slow-attention "$a" --slow-gemm "$g" \
    --profile 3 --json "$WORK/sb_${g}_$a.json" 2>&1 | grep -v warp > "$WORK/sb_${g}_$a.log"
  { echo "== serve_bench $g $a ($(( $(date +%s) - T0 )) s)"; grep -A6 "slow profile" "$WORK/sb_${g}_$a.log"
    grep "^slow \|^fast \|^apply " "$WORK/sb_${g}_$a.log"; } >> "$LOG"
  bundle
done
tail -60 "$LOG"
