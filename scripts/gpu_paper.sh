#!/usr/bin/env bash
# Issue 13: cells of a paper table in ONE lent-GPU call (carry: [".whl"]), with `train.paper`'s own resumable jobs
# split over NPROC processes on the one GPU: first every training stage (`--stage train --shard k/N`), then every cell
# (`--stage eval --shard k/N`). A cell's name hashes its model's recipe (train.paper's `Runner.recipe`: steps, demos,
# batch, training flags) and the eval settings, not the checkpoint's bytes, so the finished cells of docs/data/paper
# are copied into RUN/cells first and only the missing ones are made here; those brought back sit beside the CPU's
# and `--write-only` writes the table from all of them.
#   TARGET   table1 | table2 | table3 (default table2)
#   ARGS     train.paper's settings; they must be those of the run they join (default: the CPU run of
#            docs/paper.md, "--demo-episodes 32 --batch 32 --finetune-steps 3000")
#   SEEDS    training seeds of the headline rows (default "0 1 2"); a seed's finished cells are not made again
#   NPROC (4), BUDGET (570 s for the call), EVAL_T (seconds kept for the cells, 200)
#   RUN (runs/paper). Its demos are made there with train.paper's seed and count (the CPU's 534 MB are too big to
#   carry), in the code's physics: since pick_place's and stamp's revisions that is another recipe (`demo_physics`
#   in the key), so every model is retrained and every cell of TARGET is made anew (none of the CPU's is reused)
# $OUT: timings.txt (card, stage times, the plan before and after), cells.tgz (RUN/cells/*.json made in this call,
# each with the step and sha256 of the checkpoint it evaluated, paths relative to RUN), train.log and eval.log (each
# process's last lines). Here: `tar -xzf cells.tgz -C runs/paper --skip-old-files`, then
# `python -m train.paper TARGET ARGS --seeds ... --write-only`.
set -uo pipefail
[ -n "${SKIP_SETUP:-}" ] || { source scripts/gpu_setup.sh || exit 1; }
export XLA_PYTHON_CLIENT_PREALLOCATE=false  # several processes share the GPU
OUT_DIR="${OUT:-runs/gpu_paper_out}"; RUN="${RUN:-runs/paper}"; TARGET="${TARGET:-table2}"; N="${NPROC:-4}"
ARGS="${ARGS:---demo-episodes 32 --batch 32 --finetune-steps 3000}"; SEEDS="${SEEDS:-0 1 2}"
mkdir -p "$OUT_DIR" "$RUN/cells"; OUT_DIR="$(cd "$OUT_DIR" && pwd)"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader > "$OUT_DIR/timings.txt" 2>/dev/null || true
T0=$(date +%s); stamp() { echo "$1: $(( $(date +%s) - T0 )) s" | tee -a "$OUT_DIR/timings.txt"; }
cp -n docs/data/paper/cells/*.json "$RUN/cells/" 2>/dev/null || true  # the finished cells: not made again
touch "$RUN/cells/.start"
# shellcheck disable=SC2086
paper() { python -m train.paper "$TARGET" --run "$RUN" $ARGS --seeds $SEEDS --no-progress "$@"; }
paper --plan > "$RUN/plan_before.txt"; echo "todo before: $(grep -c todo "$RUN/plan_before.txt")" >> "$OUT_DIR/timings.txt"
if [ ! -f "$RUN/demos/manifest.json" ]; then  # one process makes them, as `train.paper` would
  paper --stage demos > "$RUN/demos.log" 2>&1; stamp demos
fi
TRAIN_MIN=$(python -c "print(max(${BUDGET:-570} - ($(date +%s) - $T0) - ${EVAL_T:-200} - 20, 60) / 60)")
for k in $(seq 0 $((N - 1))); do
  paper --stage train --shard "$k/$N" --max-minutes "$TRAIN_MIN" > "$RUN/train_$k.log" 2>&1 &
done
wait; stamp train
EVAL_MIN=$(python -c "print(max(${BUDGET:-570} - ($(date +%s) - $T0) - 20, 30) / 60)")
for k in $(seq 0 $((N - 1))); do
  paper --stage eval --shard "$k/$N" --max-minutes "$EVAL_MIN" > "$RUN/eval_$k.log" 2>&1 &
done
wait; stamp eval
paper --plan > "$RUN/plan_after.txt"; echo "todo after: $(grep -c todo "$RUN/plan_after.txt")" >> "$OUT_DIR/timings.txt"
grep todo "$RUN/plan_after.txt" >> "$OUT_DIR/timings.txt"
for stage in train eval; do
  for k in $(seq 0 $((N - 1))); do echo "== $stage shard $k"; grep -v "Failed to import" "$RUN/${stage}_$k.log" | tail -6; done \
    > "$OUT_DIR/$stage.log"
done
# the cells made here (each records the checkpoint it evaluated; the 13 MB weights stay there)
(cd "$RUN" && find cells -name '*.json' -newer cells/.start | tar -czf "$OUT_DIR/cells.tgz" -T -)
echo "brought back: $(tar -tzf "$OUT_DIR/cells.tgz" | grep -c '^cells/') cells; here: tar -xzf cells.tgz -C $RUN" \
  "--skip-old-files" | tee -a "$OUT_DIR/timings.txt"
