#!/usr/bin/env bash
# Reproduce the default model (models/maskrcnn_default.pt) and its test sets from nothing:
#   bash perception/recipes/default_model.sh
# Data: 1100 enhanced-pool training scenes (shards a: seed 1, b: seed 4, s5: seed 5), 1300
# cell-like scenes (synth --style cell: c1 seed 21, origin bin + exit tray; c2 seed 22, + brush),
# the three held-out test sets (insole, pump, cell-like). Training in four schedule phases of one
# run directory (each resumes the last):
#   1. 1100 iterations, AdamW lr 2e-3, warm-up 100, cosine (session 1; shards a + b)
#   2. warm restart lr 1e-3, 225 iterations, crop-zoom 1.35 (a 5-minute check)
#   3. warm restart lr 1e-3, 30 warm-up, cosine to iteration 3232, crop-zoom 1.5 (a + b + s5)
#   4. warm restart lr 1e-3, 30 warm-up, cosine to iteration 5799, crop-zoom 1.5
#      (a + b + s5 + c1 + c2; session 3)
# The committed model ran phases 2-4 with time-based phases (--schedule-min 5, 70, then 60
# training minutes, in resumed segments; phase 3's first segment had shards a + b only, phase 4's
# iterations 3232-3800 had c1 but not yet c2) and phase 1 in three resumed runs, so this recipe
# reproduces the schedule in iterations, not the exact bits.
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
CELL="--pool enhanced --tasks insole --style cell"
[ -f $D/train_cell_c1/annotations.json ] || $SYNTH $D/train_cell_c1 --n 700 $CELL --seed 21
[ -f $D/train_cell_c2/annotations.json ] || $SYNTH $D/train_cell_c2 --n 600 $CELL --seed 22 \
    --stations origin_bin,flipper_exit,brush
[ -f $D/test_cell/annotations.json ] || $SYNTH $D/test_cell --n 40 --pool test --tasks insole --style cell \
    --seed 9003 --test
RUN=runs/perception/default_repro
T="$PY -m perception.cli train --out $RUN --budget-min 100000 --threads 1 --snapshot-min 6"
$T --data $D/train_enhanced_a $D/train_enhanced_b --max-iters 1100
$T --data $D/train_enhanced_a $D/train_enhanced_b --restart --lr 1e-3 --warmup 30 --max-iters 1325 --zoom 1.35
$T --data $D/train_enhanced_a $D/train_enhanced_b $D/train_enhanced_s5 --restart --lr 1e-3 --warmup 30 \
    --max-iters 3232 --zoom 1.5
$T --data $D/train_enhanced_a $D/train_enhanced_b $D/train_enhanced_s5 $D/train_cell_c1 $D/train_cell_c2 \
    --restart --lr 1e-3 --warmup 30 --max-iters 5799 --zoom 1.5 --export models/maskrcnn_default.pt
