#!/usr/bin/env bash
# First real result (issue 4) on one GPU, sim config: stamp + pick_place, vanilla (Ex0) vs AT-VLA (Ex3),
# >= 200 closed-loop episodes per task, model and touch mode; plus the 1-GPU train-step throughput (issue 5).
#   bash train/gpu_result.sh [OUT]      (OUT defaults to $OUT, else runs/gpu)
# Every stage is resumable (demos reused, training resumes from checkpoints, finished eval parts kept):
# if a call is cut off by a time limit, run the same command again on the same machine.
# Pose targets relative to the state by default (docs/results.md, "Relative actions"); ACTIONS= (set, empty) for
# absolute.
set -euo pipefail
OUT_DIR="${1:-${OUT:-runs/gpu}}"
RUN="${RUN:-runs/gpu_run}"          # kept between calls on a warm machine (ignored by git)
mkdir -p "$OUT_DIR" "$RUN"
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader > "$OUT_DIR/card.txt" 2>/dev/null || true
python -c "import jax; print(jax.__version__, jax.devices())" | tee -a "$OUT_DIR/card.txt"
python -m train.main all --config sim --run "$RUN" \
  --tasks stamp pick_place --demo-episodes "${DEMOS:-256}" \
  --pretrain-steps "${PRETRAIN_STEPS:-3000}" --finetune-steps "${FINETUNE_STEPS:-2000}" --batch "${BATCH:-128}" \
  --variant Ex0 Ex3 --models finetune_Ex0 finetune_Ex3 ${ACTIONS---relative-actions} \
  --eval-tasks stamp pick_place --episodes "${EPISODES:-200}" --eval-batch "${EVAL_BATCH:-200}" \
  --no-progress 2>&1 | tee -a "$OUT_DIR/train_main.log"
python -m train.scaling --devices 1 --global-batch 128 --per-device-batch 128 --steps 50 --config sim \
  --json "$OUT_DIR/scaling_1gpu.json" 2>&1 | tee -a "$OUT_DIR/scaling.log"
cp -r "$RUN/eval" "$RUN/timings.json" "$OUT_DIR/"
for s in pretrain finetune_Ex0 finetune_Ex3; do
  mkdir -p "$OUT_DIR/$s" && cp "$RUN/$s/metrics.jsonl" "$RUN/$s/config.json" "$OUT_DIR/$s/"
done
echo "results in $OUT_DIR"
