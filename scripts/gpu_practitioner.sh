#!/usr/bin/env bash
# Issue 12, item 3 ("what a practitioner would try"): several training-side rows from scratch in ONE lent-GPU call
# (carry: [".whl"]), each the recipe with one change, on the same demos and scenes, trained in parallel processes on
# the one GPU (sim_small at batch 128 leaves most of an H100 idle), then each evaluated closed loop on the same unseen
# scenes of TASKS (one process per row and task). Rows (ROWS, default "base conv shift noema"):
#   base   the recipe as `train.main pretrain` runs it (the 16k row of docs/results.md, same card as the others)
#   conv   --set vision_stem=conv              (a small conv stem instead of the linear patch embedding)
#   shift  --aug-shift 2                       (random shift of each camera image by up to 2 px)
#   noema  --ema 0                             (no weight EMA: the recipe has 0.999)
#   state  --state-noise 0.1                   (Gaussian noise on the normalized state, against the copycat shortcut)
#   sdrop  --state-dropout 0.3                 (a sample's whole state zeroed with p = 0.3: the approach's labels
#          must then come from the images; train.servo_gain says the policy near the object plans from its state)
#   perstep --action-norm chunk_step           (action stats per chunk step and dimension, train/normalization.py)
#   wide   --set slow_layers=4 slow_width=192 slow_heads=6 slow_kv_heads=6  (a slow stream of twice the depth and 1.5x
#          the width: 2.87M params against the recipe's 1.41M, 11 MB in f32, still under the 16 MB a shipped checkpoint
#          may take)
#   dart   the recipe on DART demos (envs_mjx/dart.py: a smooth random offset of DART_SIGMA = 0.01 m std on each arm's
#          executed position, the oracle's clean command recorded; RUN/demosdart, made only when dart is in ROWS)
#   dartNN[rMM] the recipe on DART demos at SIGMA = NN mm and per-step correlation 0.MM (default 0.9; dart15r97: 1.5
#          cm, 0.97, an offset that persists ~33 steps like a policy's aim error; RUN/demosdart15r97): several in one call
#   dartNN[rMM]nKK reach-only DART (--action-noise-near 0.KK m: each arm's offset gone within KK cm of its target, so
#          the grasps are the oracle's own; dart15r97n3: 1.5 cm, 0.97, gone within 3 cm; dart15r97n1: within 1 cm, so
#          the demos also show the gripper low and off the object, where pick_place's misses hover)
#   dartNN[rMM][nKK]g the DART demos cut to their reach (before the first sub-stage) plus the clean demos whole, mixed
#          (--dart-until-grasp on RUN/demosmix_<set>: the low, offset frames of the reach with the clean oracle's
#          grasps and contact phases; dart15r97n1g: the offset gone only within 1 cm)
#   dartNN[rMM]s the same DART demos, trained only on those the oracle completed (--successful-demos: at 1.5 cm / 0.97
#          it fails unzip_bag's contact phase in half of them, wipe_vase's in 16%)
#   widedart the wide slow stream on the DART demos (against `wide`, DART alone changes)
#   approach the recipe co-trained on grounding scenes half at reset, half of the approach (envs_mjx.scenes --along
#          mixed: the reaching gripper placed near its target; RUN/scenesmixed, made only when approach is in ROWS)
#   kp     --set keypoints=16                  (16 spatial-softmax keypoints per camera added to its tokens)
#   px64   --set image_size=64 patch_size=16   (64 px cameras, patch 16: the same 16 tokens per camera as 32 px / 8;
#          trained on demos and scenes of its own rendered at 64 px, RUN/demos64 and RUN/scenes64, made only when
#          px64 is in ROWS; its eval runs the env at 64 px, the model's image_size: train/closed_loop.py)
# Rows compose with "+": a row is its pieces' flags together, on the demos its pieces ask for (at most one DART
# piece), e.g. dart15r97n3+conv (the conv stem on the reach-only DART demos) and dart15r97n3+px64 (those DART demos
# rendered at 64 px, RUN/demosdart15r97n364). In file names "+" is "_" (row_dart15r97n3_conv, eval_dart15r97n3_conv.json).
# DEMOS (256 per task), SCENES (8192 per task), STEPS (16000), BATCH (128), TASKS (the eval's: pick_place open_drawer
# stamp, the three that miss item 2), EPISODES (200), BUDGET (580 s for the call), EVAL_T (200 s kept for the eval: four rows' evals in parallel took
# 197 s on an H100, 2026-12-21), LOAD_T (70 s: each row's compile and loading, past its training budget: 373 s wall for 305 s).
# EXTRA: train.main pretrain flags added to every row (e.g. EXTRA="--init runs/d32/row_dart15r97 --lr 3e-4": a warm
# start from a row brought back by an earlier call, carried beside .whl; the row's demos are made again on a fresh machine).
# EVAL=0 stops after the export (training gets the eval's time); EVAL_ONLY=1 runs only the eval of rows already trained
# in RUN (the next call on the same warm machine, whose runs/ are kept).
# SKIP_SETUP=1 runs it where mujoco is installed (a CPU dry run with tiny numbers; TRAIN_TASKS: fewer of the six).
# $OUT: timings.txt (card, stage times, each row's steps reached), pretrain.log (each row's last lines),
# eval_<row><EVAL_TAG>.json (gpu_eval.sh's eval_all.json of the row, with the row's `train.servo_gain` on pick_place under
# "servo_gain" unless SERVO=0; SERVO_T its time box, EVAL_T's by default; SERVO_HEIGHTS the gripper's heights, cm,
# "8 10" by default: "2 4 8" shows where the steering fades), exports_<k>.tgz (two rows' exported weights each): <= 8 files for four rows.
set -uo pipefail
[ -n "${SKIP_SETUP:-}" ] || { source scripts/gpu_setup.sh || exit 1; }
export XLA_PYTHON_CLIENT_PREALLOCATE=false  # several processes share the GPU
OUT_DIR="${OUT:-runs/gpu_practitioner_out}"; RUN="${RUN:-runs/gpu_practitioner}"
ROWS="${ROWS:-base conv shift noema}"
TRAIN_TASKS="${TRAIN_TASKS:-stamp wipe_vase unscrew_lid unzip_bag pick_place open_drawer}"  # fewer: a dry run
mkdir -p "$OUT_DIR" "$RUN"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader > "$OUT_DIR/timings.txt" 2>/dev/null || true
T0=$(date +%s); stamp() { echo "$1: $(( $(date +%s) - T0 )) s" | tee -a "$OUT_DIR/timings.txt"; }
pieces() { echo "${1//+/ }"; }  # a row's pieces: dart15r97n3+conv -> dart15r97n3 conv
fn() { echo "${1//+/_}"; }      # a row's name in file names
row_args() {  # a row's train.main flags: its pieces'
  local p a=""; for p in $(pieces "$1"); do a="$a $(piece_args "$p")" || return 1; done; echo $a; }
piece_args() {
  case "$1" in
    dart[0-9]*s) echo "--successful-demos" ;;
    dart[0-9]*g) echo "--dart-until-grasp" ;;
    base|dart|dart[0-9]*|approach) echo "" ;;
    conv) echo "--set vision_stem=conv" ;;
    shift) echo "--aug-shift 2" ;;
    noema) echo "--ema 0" ;;
    state) echo "--state-noise 0.1" ;;
    sdrop) echo "--state-dropout 0.3" ;;
    perstep) echo "--action-norm chunk_step" ;;
    wide|widedart) echo "--set slow_layers=4 slow_width=192 slow_heads=6 slow_kv_heads=6" ;;
    kp) echo "--set keypoints=16" ;;
    px64) echo "--set image_size=64 patch_size=16" ;;
    *) echo "unknown row $1" >&2; return 1 ;;
  esac
}
for r in $ROWS; do row_args "$r" > /dev/null || exit 1; done
px_of() { case " $(pieces "$1") " in *" px64 "*) echo 64 ;; *) echo 32 ;; esac; }  # a row's camera size (px)
sfx() { [ "$1" = 32 ] && echo "" || echo "$1"; }                 # its demos / scenes: RUN/demos, RUN/demos64, ...
SIZES=$(for r in $ROWS; do px_of "$r"; done | sort -un)          # the sizes the rows need, rendered once each
dart_tag() { local p; for p in $(pieces "$1"); do  # its DART demos' tag (its DART piece's, less s / g)
  case "$p" in dart|widedart) echo dart ;; dart[0-9]*[sg]) echo "${p%[sg]}" ;; dart[0-9]*) echo "$p" ;; esac; done; }
is_mix() { local p; for p in $(pieces "$1"); do case "$p" in dart[0-9]*g) return 0 ;; esac; done; return 1; }
dart_noise() {  # a DART demo set's generate flags: dart -> DART_SIGMA; dartNN[rMM][nKK] -> NN mm, correlation 0.MM, near KK cm
  [ "$1" = dart ] && { echo "--action-noise ${DART_SIGMA:-0.01}"; return; }
  [[ "$1" =~ ^dart([0-9]+)(r([0-9]+))?(n([0-9]+))?$ ]] || { echo "bad DART row $1" >&2; return 1; }
  echo "--action-noise $(python -c "print(${BASH_REMATCH[1]} / 1000)")" \
    "${BASH_REMATCH[3]:+--action-noise-rho 0.${BASH_REMATCH[3]}}" \
    "${BASH_REMATCH[5]:+--action-noise-near $(python -c "print(${BASH_REMATCH[5]} / 100)")}"; }
demos_of() { local d s; d=$(dart_tag "$1"); s=$(sfx "$(px_of "$1")")  # a row's demos
  is_mix "$1" && { echo "$RUN/demosmix_$d$s"; return; }; echo "$RUN/demos$d$s"; }
# the DART demo sets (tag:px) the rows need, made once each, and those mixed with the clean demos of their size
DARTS=$(for r in $ROWS; do d=$(dart_tag "$r"); [ -z "$d" ] || echo "$d:$(px_of "$r")"; done | sort -u)
MIXES=$(for r in $ROWS; do ! is_mix "$r" || echo "$(dart_tag "$r"):$(px_of "$r")"; done | sort -u)
scenes_of() { [ "$1" = approach ] && echo "$RUN/scenesmixed" || echo "$RUN/scenes$(sfx "$(px_of "$1")")"; }  # its scenes
MIXED=""; case " $ROWS " in *" approach "*) MIXED=1 ;; esac
if [ -z "${EVAL_ONLY:-}" ]; then
uses() { local m r; for m in $MIXES; do [ "$1" = "$RUN/demos$(sfx "${m#*:}")" ] && return 0; done  # a mix row: the clean ones too
  for r in $ROWS; do [ "$(demos_of "$r")" = "$1" ] && return 0; done; return 1; }  # a row trains on demos $1
for px in $SIZES; do s=$(sfx "$px"); for t in $TRAIN_TASKS; do
  uses "$RUN/demos$s" && [ ! -f "$RUN/demos${s}_$t/manifest.json" ] && python -m envs_mjx.generate --task "$t" --episodes "${DEMOS:-256}" --seed 0 \
    --horizon 200 --chunk "${DEMOS:-256}" --image-size "$px" --out "$RUN/demos${s}_$t" > "$RUN/gen${s}_$t.log" 2>&1 &
  [ -f "$RUN/scenes${s}_$t/manifest.json" ] || python -m envs_mjx.scenes --task "$t" --scenes "${SCENES:-8192}" --seed 1000 \
    --chunk 1024 --image-size "$px" --out "$RUN/scenes${s}_$t" > "$RUN/scenes${s}_$t.log" 2>&1 &
done; done
for m in $DARTS; do d=${m%:*}; px=${m#*:}; ds="$d$(sfx "$px")"; for t in $TRAIN_TASKS; do
  # shellcheck disable=SC2046
  [ -f "$RUN/demos${ds}_$t/manifest.json" ] || python -m envs_mjx.generate --task "$t" --episodes "${DEMOS:-256}" --seed 0 \
    --horizon 200 --chunk "${DEMOS:-256}" --image-size "$px" $(dart_noise "$d") --out "$RUN/demos${ds}_$t" > "$RUN/gen${ds}_$t.log" 2>&1 &
done; done
if [ -n "$MIXED" ]; then for t in $TRAIN_TASKS; do
  [ -f "$RUN/scenesmixed_$t/manifest.json" ] || python -m envs_mjx.scenes --task "$t" --scenes "${SCENES:-8192}" --seed 1000 \
    --chunk 1024 --along mixed --out "$RUN/scenesmixed_$t" > "$RUN/scenesmixed_$t.log" 2>&1 &
done; fi
wait; stamp demos
[ -z "$MIXED" ] || python -c "from envs_mjx.scenes import merge_scenes; merge_scenes([f'$RUN/scenesmixed_{t}' for t in '$TRAIN_TASKS'.split()], '$RUN/scenesmixed')"
for m in $DARTS; do ds="${m%:*}$(sfx "${m#*:}")"
  python -c "from train.demos import merge; merge([f'$RUN/demos${ds}_{t}' for t in '$TRAIN_TASKS'.split()], '$RUN/demos$ds')"; done
for px in $SIZES; do s=$(sfx "$px")
  ! uses "$RUN/demos$s" || python -c "from train.demos import merge; merge([f'$RUN/demos${s}_{t}' for t in '$TRAIN_TASKS'.split()], '$RUN/demos$s')"
  python -c "from envs_mjx.scenes import merge_scenes; merge_scenes([f'$RUN/scenes${s}_{t}' for t in '$TRAIN_TASKS'.split()], '$RUN/scenes$s')"
done
for m in $MIXES; do d=${m%:*}; s=$(sfx "${m#*:}")
  python -c "from train.demos import merge; merge(['$RUN/demos$s', '$RUN/demos$d$s'], '$RUN/demosmix_$d$s', mix=True)"; done
[ "${EVAL:-1}" = 0 ] && EVAL_T=0
LEFT=$(( ${BUDGET:-580} - ($(date +%s) - T0) - ${EVAL_T:-200} - ${LOAD_T:-70} - 15 ))  # LOAD_T: compile + loading past the budget
echo "pretrain time budget per row: $LEFT s" | tee -a "$OUT_DIR/timings.txt"
for r in $ROWS; do
  # shellcheck disable=SC2046
  python -m train.main pretrain --run "$RUN/row_$(fn "$r")" --demos "$(demos_of "$r")" --tasks $TRAIN_TASKS --steps "${STEPS:-16000}" \
    --batch "${BATCH:-128}" --ckpt-every "${STEPS:-16000}" --max-minutes "$(python -c "print(max($LEFT, 30) / 60)")" \
    --scenes "$(scenes_of "$r")" $(row_args "$r") ${EXTRA:-} --no-progress > "$RUN/pretrain_$(fn "$r").log" 2>&1 &
done
wait; stamp pretrain
for r in $ROWS; do f=$(fn "$r")
  echo "== $r ($(row_args "$r")): $(python -c "from train import checkpoint as c; print('step', c.read_meta(c.latest('$RUN/row_$f/pretrain/ckpt'))['step'])" 2>/dev/null || echo 'no checkpoint')" | tee -a "$OUT_DIR/timings.txt"
  grep -v "Failed to import" "$RUN/pretrain_$f.log" | tail -4
done > "$OUT_DIR/pretrain.log"
# each row's weights, params only (train.export: ~5.5 MB for sim_small; a training checkpoint with its AdamW moments
# and EMA is ~20 MB, over $OUT's 16 MB a file), two rows per tarball (a row over 7 MB alone): exports_1.tgz, ...
n=0; set -- ; for r in $ROWS; do f=$(fn "$r")
  [ -d "$RUN/row_$f/pretrain/ckpt" ] || continue
  python -m train.export --model "$RUN/row_$f/pretrain" --out "$RUN/export/row_$f" --demos "$(demos_of "$r")" > /dev/null 2>&1 || continue
  if [ "$(du -sm "$RUN/export/row_$f" | cut -f1)" -gt 7 ]; then  # a big row (wide: ~11 MB) goes alone
    n=$((n + 1)); tar -czf "$OUT_DIR/exports_$n.tgz" -C "$RUN/export" "row_$f"; continue
  fi
  set -- "$@" "row_$f"
  if [ $# = 2 ]; then n=$((n + 1)); tar -czf "$OUT_DIR/exports_$n.tgz" -C "$RUN/export" "$@"; set -- ; fi
done
[ $# = 0 ] || { n=$((n + 1)); tar -czf "$OUT_DIR/exports_$n.tgz" -C "$RUN/export" "$@"; }
stamp export
fi
[ "${EVAL:-1}" = 0 ] && exit 0
for r in $ROWS; do  # every row's eval at once: one process per row and task
  f=$(fn "$r"); [ -d "$RUN/row_$f/pretrain/ckpt" ] || continue
  e="$f${EVAL_TAG:-}"  # EVAL_TAG: a second eval of the same rows (e.g. EXEC=4 EVAL_TAG=_4) beside the first
  ( GPU_SETUP_DONE=1 MODEL="$RUN/row_$f/pretrain" OUT="$RUN/evalout_$e" RUN="$RUN/eval_$e" TASKS="${TASKS:-pick_place open_drawer stamp}" \
      EVAL_T="${EVAL_T:-200}" bash scripts/gpu_eval.sh > "$RUN/evalout_$e.log" 2>&1
    cp "$RUN/evalout_$e/eval_all.json" "$OUT_DIR/eval_$e.json" 2>/dev/null  # kept if the servo test is cut off
    [ "${SERVO:-1}" = 0 ] || timeout "${SERVO_T:-${EVAL_T:-200}}" python -m train.servo_gain --model "$RUN/row_$f/pretrain" \
      --task pick_place --offsets 0 2 4 --heights ${SERVO_HEIGHTS:-8 10} --step 3 --blind --json "$RUN/servo_$e.json" > "$RUN/servo_$e.log" 2>&1
    python -c "import json, os, sys; e = json.load(open(sys.argv[1])); s = sys.argv[2]
if os.path.exists(s): e['servo_gain'] = json.load(open(s))
json.dump(e, open(sys.argv[3], 'w'), indent=1)" "$RUN/evalout_$e/eval_all.json" "$RUN/servo_$e.json" "$OUT_DIR/eval_$e.json" 2>/dev/null ) &
done
wait; stamp eval
for r in $ROWS; do echo "== $r"; tail -3 "$RUN/evalout_$(fn "$r")${EVAL_TAG:-}.log" 2>/dev/null; done
