#!/usr/bin/env bash
# Closed-loop eval of one model on every task in one lent-GPU call (carry: [".whl"] and the model folder if it is
# not tracked): one process per task in parallel, EPISODES unseen scenes each (eval seed SEED; EXEC actions per
# chunk while both grippers are free, HELD while one holds: 16 / 4, the schedule of the GPU rows so far (train.main now re-plans every step while holding, 16 / 1); HELD=0 = EXEC always).
# MODEL (a run's pretrain folder or an exported checkpoint), TASKS, EPISODES (200), EXEC (16), HELD (4), SEED (1000),
# EVAL_T (per-task timeout, 120 s), RUN. $OUT gets eval_all.json (every task's table) and the logs' tails.
# Sourced by gpu_recipe.sh after training (gpu_setup.sh already done there).
set -uo pipefail
[ -n "${GPU_SETUP_DONE:-}" ] || { source scripts/gpu_setup.sh || exit 1; export XLA_PYTHON_CLIENT_PREALLOCATE=false; }
OUT_DIR="${OUT:-runs/gpu_eval_out}"; RUN="${RUN:-runs/gpu_eval}"; MODEL="${MODEL:?MODEL=dir of the model to evaluate}"
TASKS="${TASKS:-stamp wipe_vase unscrew_lid unzip_bag pick_place open_drawer}"
mkdir -p "$OUT_DIR" "$RUN"
E0=$(date +%s)
for t in $TASKS; do
  timeout "${EVAL_T:-120}" python -m train.main eval --run "$RUN/eval_$t" --models "$MODEL" --eval-tasks "$t" \
    --episodes "${EPISODES:-200}" --eval-batch "${EPISODES:-200}" --exec-steps "${EXEC:-16}" --exec-steps-held "${HELD:-4}" --eval-seed "${SEED:-1000}" \
    --no-progress > "$RUN/eval_$t.log" 2>&1 &
done
wait; echo "eval: $(( $(date +%s) - E0 )) s" | tee -a "$OUT_DIR/timings.txt"
for t in $TASKS; do echo "== $t"; grep -v "Failed to import" "$RUN/eval_$t.log" | tail -4; done > "$OUT_DIR/eval_logs.txt"
python - "$RUN" "$OUT_DIR" $TASKS <<'PY'
import json, os, sys
run, out, tasks = sys.argv[1], sys.argv[2], sys.argv[3:]
evals = {t: json.load(open(f"{run}/eval_{t}/eval/eval.json")) for t in tasks if os.path.exists(f"{run}/eval_{t}/eval/eval.json")}
json.dump(evals, open(f"{out}/eval_all.json", "w"), indent=1)
for t, e in evals.items():
    print(t, [(s["name"], round(s["rate"], 3), [round(c, 3) for c in s["ci95"]]) for s in e["evals"][0]["tasks"][t]["none"]["stages"]])
PY
