#!/bin/bash
# One GPU call: is the sweep bit-reproducible on a GPU? The smoke preset twice, each in its own
# process from an empty directory (dataset simulated with MJX each time), then every array of the
# two compared bit for bit (python -m experiments.compare). Back as $OUT/gpu.tgz.part-*.
#   BUDGET=240 bash .gpu_src/benchmarks/gpu_determinism.sh   (results/gpu beside the repo copy)
# PACK=0: leave the packing to a calling script.
# PRESET=tiny: the same check in seconds (its dataset comes from C MuJoCo, so MJX is not in it).
source "$(dirname "$0")/gpu_common.sh"
PRESET=${PRESET:-smoke}
LOG=../results/gpu/determinism; mkdir -p $LOG
for run in a b; do
  [ $(left) -gt 30 ] && timeout $(( $(left) - 20 )) python3 -m experiments.sweep --preset $PRESET \
    --out $LOG/${PRESET}_$run --until explore --no-progress > $LOG/${PRESET}_$run.log 2>&1
  stamp "$PRESET $run" $? | tee -a $LOG/env.log
done
python3 -m experiments.compare $LOG/${PRESET}_a $LOG/${PRESET}_b --out $LOG/compare_$PRESET.json \
  > $LOG/compare_$PRESET.log 2>&1
stamp "compare $PRESET" $? | tee -a $LOG/env.log
head -20 $LOG/compare_$PRESET.log
rm -rf $LOG/${PRESET}_*/cae/checkpoint
[ "${PACK:-1}" = 1 ] && pack_results
