#!/bin/bash
# One shorter GPU call, for when too little device time is left for the whole paper preset: the
# exploration-scan variants (gpu_scan_variants.sh), then the paper dataset's stage times again
# (compiles now apart from plan, render and simulate). Back as $OUT/gpu.tgz.part-*.
#   BUDGET=420 bash .gpu_src/benchmarks/gpu_scan_sim.sh   (results/gpu beside the repo copy)
source "$(dirname "$0")/gpu_common.sh"
SIM_S=${SIM_S:-175}  # kept for the simulation benchmark
BUDGET=$(( $(left) - SIM_S )) PACK=0 bash benchmarks/gpu_scan_variants.sh
LOG=../results/gpu/sim; mkdir -p $LOG
timeout $(( $(left) - 20 )) python3 benchmarks/sim_throughput.py --out $LOG/sim.json \
  --c-interactions 512 --dataset-out ../results/gpu/paper_v2.npz > $LOG/sim.log 2>&1
stamp sim $? | tee -a $LOG/sim.log
tail -12 $LOG/sim.log
rm -f ../results/gpu/paper_v2.npz  # the dataset itself is too large to bring back
pack_results
