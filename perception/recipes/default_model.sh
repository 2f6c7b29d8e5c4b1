#!/usr/bin/env bash
# Reproduce the default model (models/maskrcnn_default.pt) and its test sets from nothing:
#   bash perception/recipes/default_model.sh
# Data: 800 enhanced-pool training scenes (shards a: seed 1, b: seed 4), the two held-out test
# sets; then one training run of the full schedule. The committed model was trained with the same
# data and schedule in two resumed runs (run 1 on shard a only, iterations 1-~370; see
# docs/perception.md), so a single run reproduces the recipe, not the exact bits.
set -euo pipefail
cd "$(dirname "$0")/../.."
PY=.venv/bin/python
SYNTH="nice -n 10 $PY -m perception.synth.generate"
D=data/perception
[ -f $D/train_enhanced_a/annotations.json ] || $SYNTH $D/train_enhanced_a --n 300 --pool enhanced --seed 1
[ -f $D/train_enhanced_b/annotations.json ] || $SYNTH $D/train_enhanced_b --n 500 --pool enhanced --seed 4
[ -f $D/test_insole/annotations.json ] || $SYNTH $D/test_insole --n 30 --pool test --tasks insole --seed 9001 --test
[ -f $D/test_pump/annotations.json ] || $SYNTH $D/test_pump --n 30 --pool test --tasks pump --seed 9002 --test
nice -n 10 $PY -m perception.cli train --data $D/train_enhanced_a $D/train_enhanced_b \
    --out runs/perception/default_repro --max-iters 1300 --budget-min 100000 --threads 1 \
    --snapshot-min 6 --export models/maskrcnn_default.pt
