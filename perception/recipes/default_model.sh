#!/usr/bin/env bash
# Reproduce the default model (models/maskrcnn_default.pt) and its test sets from nothing:
#   bash perception/recipes/default_model.sh
# Data: 1100 enhanced-pool training scenes (shards a: seed 1, b: seed 4, s5: seed 5), the two
# held-out test sets. Training in three schedule phases of one run directory (each resumes the last):
#   1. 1100 iterations, AdamW lr 2e-3, warm-up 100, cosine (session 1; shards a + b)
#   2. warm restart lr 1e-3, 225 iterations, crop-zoom 1.35 (a 5-minute check)
#   3. warm restart lr 1e-3, 30 warm-up, cosine to iteration 3232, crop-zoom 1.5 (a + b + s5)
# The committed model ran phases 2-3 with time-based phases (--schedule-min 5, then 70 training
# minutes, in 15-minute resumed segments; phase 3's first segment had shards a + b only) and phase 1
# in three resumed runs, so this recipe reproduces the schedule in iterations, not the exact bits.
set -euo pipefail
cd "$(dirname "$0")/../.."
PY=.venv/bin/python
SYNTH="nice -n 10 $PY -m perception.synth.generate"
D=data/perception
[ -f $D/train_enhanced_a/annotations.json ] || $SYNTH $D/train_enhanced_a --n 300 --pool enhanced --seed 1
[ -f $D/train_enhanced_b/annotations.json ] || $SYNTH $D/train_enhanced_b --n 500 --pool enhanced --seed 4
[ -f $D/train_enhanced_s5/annotations.json ] || $SYNTH $D/train_enhanced_s5 --n 300 --pool enhanced --seed 5
[ -f $D/test_insole/annotations.json ] || $SYNTH $D/test_insole --n 30 --pool test --tasks insole --seed 9001 --test
[ -f $D/test_pump/annotations.json ] || $SYNTH $D/test_pump --n 30 --pool test --tasks pump --seed 9002 --test
RUN=runs/perception/default_repro
T="$PY -m perception.cli train --out $RUN --budget-min 100000 --threads 1 --snapshot-min 6"
$T --data $D/train_enhanced_a $D/train_enhanced_b --max-iters 1100
$T --data $D/train_enhanced_a $D/train_enhanced_b --restart --lr 1e-3 --warmup 30 --max-iters 1325 --zoom 1.35
$T --data $D/train_enhanced_a $D/train_enhanced_b $D/train_enhanced_s5 --restart --lr 1e-3 --warmup 30 \
    --max-iters 3232 --zoom 1.5 --export models/maskrcnn_default.pt
