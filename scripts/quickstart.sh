#!/usr/bin/env bash
# One command on a fresh machine: install, make the rig's lift_fragile demonstrations, train a
# policy on them and evaluate it in the rig, printing its success rate with a Wilson 95% interval.
#   bash scripts/quickstart.sh [extra --config.x=y overrides for train.py]
# The default is the ladder's first rung (scripts/ladder.sh): the tiny preset fed the robot state
# plus the objects' poses (no perception), which trains in minutes on 2 CPU cores. On the same
# recipe lift_fragile scored 40 / 50 and press_stamp 20 / 50 (TASK=press_stamp; README, "Quick start").
# RUNG=full trains the multisensory rig preset (image, point cloud, tactile, state, text) instead.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/install.sh
RUNG=${RUNG:-privileged} TASK=${TASK:-lift_fragile} STEPS=${STEPS:-10000} EVAL_EPISODES=${EVAL_EPISODES:-50} \
  OUT=${OUT:-runs/quickstart} bash scripts/ladder.sh --config.progress_bar=False "$@"
