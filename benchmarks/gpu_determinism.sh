#!/bin/bash
# One GPU call: is the sweep bit-reproducible on a GPU? The smoke preset twice, each in its own
# process from an empty directory (dataset simulated with MJX each time), then every array of the
# two compared bit for bit (python -m experiments.compare). Back as $OUT/gpu.tgz.part-*.
#   BUDGET=240 bash .gpu_src/benchmarks/gpu_determinism.sh   (results/gpu beside the repo copy)
# PACK=0: leave the packing to a calling script.
source "$(dirname "$0")/gpu_common.sh"
LOG=../results/gpu/determinism; mkdir -p $LOG
for run in a b; do
  [ $(left) -gt 30 ] && timeout $(( $(left) - 20 )) python3 -m experiments.sweep --preset smoke \
    --out $LOG/smoke_$run --until explore --no-progress > $LOG/smoke_$run.log 2>&1
  stamp "smoke $run" $? | tee -a $LOG/env.log
done
python3 -m experiments.compare $LOG/smoke_a $LOG/smoke_b --out $LOG/compare.json \
  > $LOG/compare.log 2>&1
stamp compare $? | tee -a $LOG/env.log
head -20 $LOG/compare.log
rm -rf $LOG/smoke_*/cae/checkpoint
[ "${PACK:-1}" = 1 ] && pack_results
