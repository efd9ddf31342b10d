#!/bin/bash
# One GPU call (under the device tool's 10-minute limit; BUDGET seconds, default 580): the
# exploration-scan benchmark, the simulation benchmark with the paper dataset, the encoder
# benchmark, and the paper preset's main comparison up to the explore stage with what is left.
# Results go to $OUT; the sweep folder comes back as gpu.tgz.part-* (split under 16 MB). Run from
# a copy of the repo (cd'd into below); results/ sits beside that copy. Finish on a CPU with
# pingouin:
#   python -m experiments.sweep --preset paper --only main --out results/gpu/sweep \
#       --dataset results/gpu/paper.npz
BUDGET=${BUDGET:-580}
source "$(dirname "$0")/gpu_common.sh"
{ nvidia-smi -L; nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv; } > $OUT/scan.log
timeout $(( $(left) < 120 ? $(left) : 120 )) python3 benchmarks/exploration_scan.py --runs 200 --steps 400 --reference-runs 1 \
   --out $OUT/scan.json >> $OUT/scan.log 2>&1; stamp scan $? | tee -a $OUT/scan.log
mkdir -p ../results/gpu
timeout $(( $(left) - 10 < 170 ? $(left) - 10 : 170 )) python3 benchmarks/sim_throughput.py --out $OUT/sim.json --c-interactions 512 \
   --dataset-out ../results/gpu/paper.npz > $OUT/sim.log 2>&1; stamp sim $? | tee -a $OUT/sim.log
[ $(left) -gt 40 ] && timeout 60 python3 benchmarks/encoder_training.py --cae-steps 20 \
   --out $OUT/enc.json > $OUT/enc.log 2>&1; stamp enc $? | tee -a $OUT/enc.log
DS=../results/gpu/paper.npz; [ -f $DS ] || DS=../results/paper_cpu/dataset.npz
[ $(left) -gt 40 ] && timeout $(( $(left) - 15 )) python3 -m experiments.sweep --preset paper --only main \
   --out ../results/gpu/sweep --dataset $DS --until explore --no-progress > $OUT/sweep.log 2>&1
stamp sweep $? | tee -a $OUT/sweep.log
pack_results
