#!/bin/bash
# One GPU call (under the device tool's 10-minute limit): the simulation benchmark with the paper
# dataset, the paper preset's main comparison up to the explore stage, the exploration-scan and
# encoder benchmarks. Results go to $OUT; the sweep folder comes back as gpu.tgz.part-* (split
# under 16 MB). Run from a copy of the repo (cd'd into below); results/ sits beside that copy.
# Finish on a CPU with pingouin: python -m experiments.sweep --preset paper --only main
#   --out results/gpu/sweep --dataset results/gpu/paper.npz
set -u
export PYTHONUNBUFFERED=1
T0=$(date +%s)
left() { echo $(( 580 - ($(date +%s) - T0) )); }
cd "$(dirname "$0")/.."
nvidia-smi -L > $OUT/sim.log
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv >> $OUT/sim.log
mkdir -p ../results/gpu
timeout 200 python3 benchmarks/sim_throughput.py --out $OUT/sim.json --c-interactions 512 \
   --dataset-out ../results/gpu/paper.npz >> $OUT/sim.log 2>&1; echo "sim rc=$? t=$(( $(date +%s) - T0 ))" | tee -a $OUT/sim.log
DS=../results/gpu/paper.npz; [ -f $DS ] || DS=../results/paper_cpu/dataset.npz
timeout $(( $(left) - 110 )) python3 -m experiments.sweep --preset paper --only main --out ../results/gpu/sweep \
   --dataset $DS --until explore --no-progress > $OUT/sweep.log 2>&1; echo "sweep rc=$? t=$(( $(date +%s) - T0 ))" | tee -a $OUT/sweep.log
timeout 60 python3 benchmarks/exploration_scan.py --runs 200 --steps 400 --reference-runs 1 --out $OUT/scan.json > $OUT/scan.log 2>&1; echo "scan rc=$? t=$(( $(date +%s) - T0 ))" | tee -a $OUT/scan.log
timeout $(( $(left) - 15 )) python3 benchmarks/encoder_training.py --cae-steps 20 --out $OUT/enc.json > $OUT/enc.log 2>&1; echo "enc rc=$? t=$(( $(date +%s) - T0 ))" | tee -a $OUT/enc.log
cd .. && tar czf - results/gpu | split -b 15M - $OUT/gpu.tgz.part-; ls -la $OUT
