#!/usr/bin/env bash
# One round of expert takeover (DAgger's data aggregation) on a trained ladder policy:
#   CKPT=runs/ladder/full_press_stamp/train RUNG=full TASK=press_stamp bash scripts/takeover.sh
# 1. the policy drives EPISODES episodes for a random number of control steps (TAKEOVER="MIN MAX"),
#    the scripted expert takes over and finishes each; the expert's part is written as
#    $OUT/data/mla_rig_<task>_takeover/1.0.0 (python -m mla_jax.sim.takeover), with a statistics
#    file giving it the checkpoint's normalization;
# 2. scripts/ladder.sh fine-tunes the checkpoint for STEPS steps (peak LR) on the original
#    demonstrations and the takeovers together, and evaluates it as every rung is evaluated.
# Pass the ladder settings the checkpoint trained with (RUNG, BATCH, POINT_POS, ...): they are
# read by scripts/ladder.sh. Extra arguments go to train.py.
# NOISE_SCALE: the policy's sampling noise scale while it drives (default: its checkpoint's).
# PRIOR=a,b: earlier rounds' takeover datasets (their <root>/<name>/1.0.0 dirs) trained on along
# with this round's (DAgger aggregates every round); each dataset, demonstrations included, is
# drawn with equal weight.
set -euo pipefail
cd "$(dirname "$0")/.."
CKPT=${CKPT:?CKPT=a trained checkpoint: a run workdir or one of its checkpoints/<step> dirs}
TASK=${TASK:-press_stamp}
EPISODES=${EPISODES:-150}
TAKEOVER=${TAKEOVER:-4 60}
DEMOS=${DEMOS:-runs/ladder/demos}
OUT=${OUT:-runs/ladder/takeover_${TASK}}
demos="$DEMOS/mla_rig_$TASK/1.0.0"
takeovers="$OUT/data/mla_rig_${TASK}_takeover/1.0.0"
if [ ! -f "$demos/dataset_info.json" ]; then
  echo "$demos: no demonstrations (the ones $CKPT trained on; DEMOS=their root)" >&2; exit 2
fi
IFS=',' read -ra rounds <<< "${PRIOR:-}"
for d in "${rounds[@]}"; do
  if [ ! -f "$d/dataset_info.json" ]; then echo "PRIOR: $d is not a TFDS dataset dir" >&2; exit 2; fi
done
if [ ! -f "$takeovers/dataset_info.json" ]; then
  # shellcheck disable=SC2086
  python -m mla_jax.sim.takeover --checkpoint "$CKPT" --task "$TASK" --episodes "$EPISODES" \
    --takeover $TAKEOVER --seed "${SEED:-2}" --out "$OUT/data" --statistics-out "$OUT/data/stats.json" --no-progress \
    ${NOISE_SCALE:+--noise-scale "$NOISE_SCALE"}
fi
# Each earlier round is linked under a name of its own (the pipeline keys datasets by their
# folder's name), with the checkpoint's statistics entry.
prior=""
for i in "${!rounds[@]}"; do
  link="$OUT/data/prior/mla_rig_${TASK}_takeover_round$((i + 1))/1.0.0"
  mkdir -p "$(dirname "$link")" && ln -sfn "$(realpath "${rounds[$i]}")" "$link"
  prior="$prior,$link"
done
if [ -n "$prior" ]; then
  python - "$OUT/data/stats.json" "$TASK" "${#rounds[@]}" <<'PY'
import sys
from mla_jax.data.normalization import load_stats, save_stats
from mla_jax.sim.takeover import dataset_name
path, task, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
stats = load_stats(path)
stats.update({f"{dataset_name(task)}_round{i + 1}": stats[dataset_name(task)] for i in range(n)})
save_stats(path, stats)
PY
fi
DEMOS="$DEMOS" OUT="$OUT" TASK="$TASK" STEPS="${STEPS:-3000}" LR="${LR:-3e-4}" bash scripts/ladder.sh \
  --config.init_from="$CKPT" --config.data.dataset_dirs="$demos$prior,$takeovers" \
  --config.data.statistics_file="$OUT/data/stats.json" "$@"
