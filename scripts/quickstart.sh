#!/usr/bin/env bash
# One command on a fresh machine: install, make the rig's default demonstrations, train the
# small preset's SFT stage on them, and evaluate the result in the rig.
#   bash scripts/quickstart.sh [extra --config.x=y overrides for train.py]
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/install.sh
python train.py --config configs/sft.py --config.steps=300 --config.save_every=100 \
  --config.workdir=runs/quickstart --config.data.demo_tasks=press_stamp,lift_fragile "$@"
python evaluate.py --checkpoint runs/quickstart --tasks press_stamp,lift_fragile --episodes 8 --batch 8
