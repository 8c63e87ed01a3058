#!/usr/bin/env bash
# The whole per-task pipeline, each stage resumable and skipped once its result exists:
#   demos -> policy (BC) -> policy evaluation (reference, basin) -> N2M rollouts of that policy
#   -> N2M training -> held-out evaluation on real captures -> closed-loop reposition trials.
#
#   scripts/task_pipeline.sh pick              # all stages
#   STAGES="n2m_train n2m_eval" scripts/task_pipeline.sh pick
#
# Sizes (environment, defaults below): DEMOS, POLICY_EPOCHS, POLICY_MINUTES, SUCCESSES,
# N2M_ITEMS, N2M_MINUTES, TRIALS, PRETRAINED (an encoder.pt, optional), N2M_TRAIN_ARGS (more
# n2m.train flags, e.g. "--view_source simulator --crop_radius_m 3.5"), LAYOUTS (scenarios whose
# scenes the N2M rollouts take in turn, e.g. "drop pick_drop"; then set ROLLOUTS to a new
# folder, a collection keeps its parameters), ROLLOUTS (the rollout folder). Results land in
# artifacts/ (small, committed) and outputs/ (large, ignored). Every command is printed.
set -euo pipefail
cd "$(dirname "$0")/.."
TASK=${1:?usage: scripts/task_pipeline.sh TASK}
PY=${PY:-.venv/bin/python}
DEMOS=${DEMOS:-300}
POLICY_EPOCHS=${POLICY_EPOCHS:-40}
POLICY_MINUTES=${POLICY_MINUTES:-40}
SUCCESSES=${SUCCESSES:-100}
N2M_ITEMS=${N2M_ITEMS:-3200}
N2M_MINUTES=${N2M_MINUTES:-15}
TRIALS=${TRIALS:-50}
EVAL_SEED=1000  # scenes no collection uses (their base seeds are < 1000)
STAGES=${STAGES:-"demos policy policy_eval n2m_collect n2m_train n2m_eval reposition"}
TCMALLOC=/usr/lib/x86_64-linux-gnu/libtcmalloc_minimal.so.4
[ -f "$TCMALLOC" ] && export LD_PRELOAD=$TCMALLOC

DEMO_DIR=outputs/demos/${TASK}_wide
ROLLOUTS_SET=${ROLLOUTS:-}
ROLLOUTS=${ROLLOUTS:-outputs/n2m_rollouts/${TASK}_v2}
POLICY_DIR=artifacts/policies/${TASK}
CHECKPOINT=artifacts/checkpoints/${TASK}.pt
DONE=outputs/pipeline/${TASK}  # stage markers (ignored folder)
# Training is marked per rollout folder: a new collection (ROLLOUTS) is trained, not skipped.
TRAIN_DONE=$DONE.n2m_train${ROLLOUTS_SET:+.$(basename "$ROLLOUTS")}.done
mkdir -p outputs/pipeline

run() { echo "+ $*" >&2; "$@"; }
want() { [[ " $STAGES " == *" $1 "* ]]; }

if want demos; then
  run $PY -m n2m_drake.policies.collect_demos --task "$TASK" --num "$DEMOS" \
    --output_dir "$DEMO_DIR" --workers 2
fi

if want policy && [ ! -f "$DONE.policy.done" ]; then
  run $PY -m n2m_drake.policies.train --task "$TASK" --policy cnn --demos "$DEMO_DIR" \
    --output_dir "outputs/train/$TASK" --epochs "$POLICY_EPOCHS" \
    --max_minutes "$POLICY_MINUTES" --no_progress 2> "outputs/policy_train_$TASK.log"
  run_dir=$(sed -n 's/^run directory: //p' "outputs/policy_train_$TASK.log" | tail -1)
  mkdir -p "$POLICY_DIR"
  cp "$run_dir/checkpoint_best.pt" "$POLICY_DIR/cnn.pt"
  cp "$run_dir/config.json" "$POLICY_DIR/cnn_train_config.json"
  cp "$run_dir/metrics.json" "$POLICY_DIR/cnn_train_metrics.json"
  echo "$run_dir" > "$DONE.policy.done"
fi

if want policy_eval; then
  for poses in ${EVAL_POSES:-reference region:basin}; do
    out=$POLICY_DIR/cnn_eval_${poses#region:}.json
    [ -f "$DONE.eval_${poses#region:}.done" ] || run $PY -m n2m_drake.policies.evaluate --task "$TASK" \
      --policy "$POLICY_DIR/cnn.pt" --poses "$poses" --trials "$TRIALS" --seed "$EVAL_SEED" \
      --copy_to "$out"
    touch "$DONE.eval_${poses#region:}.done"
  done
fi

if want n2m_collect; then
  run $PY -m n2m_drake.n2m.data.collect --task "$TASK" --policy "$POLICY_DIR/cnn.pt" \
    --successes "$SUCCESSES" --output_dir "$ROLLOUTS" --workers 2 ${LAYOUTS:+--layouts $LAYOUTS}
fi

if want n2m_train && [ ! -f "$TRAIN_DONE" ]; then
  run $PY -m n2m_drake.n2m.train --task "$TASK" --data "$ROLLOUTS" \
    --items_per_epoch "$N2M_ITEMS" --max_minutes "$N2M_MINUTES" --no_progress \
    --copy_to "$CHECKPOINT" ${PRETRAINED:+--pretrained "$PRETRAINED"} ${N2M_TRAIN_ARGS:-}
  touch "$TRAIN_DONE"
fi

if want n2m_eval; then
  run $PY -m n2m_drake.n2m.evaluate --checkpoint "$CHECKPOINT" --data "$ROLLOUTS" \
    --output "artifacts/checkpoints/$TASK.eval.json"
fi

if want reposition; then
  run $PY -m n2m_drake.experiments.reposition --task "$TASK" \
    --predictors n2m oracle reachability heuristic stay --trials "$TRIALS" \
    --policy "$POLICY_DIR/cnn.pt" --output "artifacts/reposition/$TASK.json"
fi
