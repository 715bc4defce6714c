#!/usr/bin/env bash
# Trains the `paper` preset on Human3.6M on a GPU machine, from a float16 data cache, within a wall-clock budget.
#   usage (from the repository root):  bash device/train_paper.sh [HORIZON, default 10] [MINUTES, default 7]
#   first, where the data is:  mgcn-cache --dataset h36m --out .cache/h36m.npz   (.cache/ is ignored: never
#                              committed), then copy .cache/ into the GPU machine's checkout
#   afterwards:                mgcn-checkpoint join OUT/h36m-paper-t10/best.part* --out runs/h36m-paper-t10/best.pt
# Needs PyTorch with CUDA and nvidia-smi; the repository runs from its tree (no install). Writes into $OUT
# (default: ./out): train.log, log.jsonl, and the best weights as float16 parts of at most 15 MiB, for transfers
# that limit file size. Adam's state is not among them, so a run cannot be resumed from what it writes.
set -euo pipefail
horizon=${1:-10}
minutes=${2:-7}
export PYTHONPATH=$PWD PYTHONUNBUFFERED=1
OUT=${OUT:-$PWD/out}
mkdir -p "$OUT"
run=/tmp/h36m-paper-t$horizon
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
python3 -m model.train --dataset h36m --horizon "$horizon" --preset paper --data-cache .cache/h36m.npz \
  --epochs 100 --batch-size 256 --ema 0.999 --velocity-weight 1.0 --mirror 0.5 --reverse 0.5 \
  --max-minutes "$minutes" --threads 8 --out "$run" 2>&1 | grep -v "it/s\|batch/s" | tee "$OUT/train.log"
cp "$run/log.jsonl" "$OUT/log.jsonl"
python3 -m model.checkpoint split "$run/best.pt" "$OUT/h36m-paper-t$horizon"
