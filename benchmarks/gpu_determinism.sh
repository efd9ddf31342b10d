#!/bin/bash
# Is the sweep bit-reproducible on a GPU? The smoke preset twice, each in its own process from an
# empty directory (dataset simulated with MJX each time), then every array of the two compared
# bit for bit (python -m experiments.compare); results under results/gpu/determinism/.
#   TIME_LIMIT=240 bash benchmarks/gpu_determinism.sh
# PRESET=tiny: the same check in seconds (its dataset comes from C MuJoCo, so MJX is not in it).
# MODE=det: both runs with XLA's deterministic GPU ops (--xla_gpu_deterministic_ops=true: no
# atomics in scatters, no timing-based autotuning); files tagged <preset>_det.
source "$(dirname "$0")/gpu_common.sh"
PRESET=${PRESET:-smoke}
TAG=$PRESET
if [ "${MODE:-}" = det ]; then
  export XLA_FLAGS="${XLA_FLAGS:-} --xla_gpu_deterministic_ops=true"; TAG=${PRESET}_det
fi
LOG=results/gpu/determinism; mkdir -p $LOG
echo "$TAG XLA_FLAGS=${XLA_FLAGS:-}" >> $LOG/env.log
for run in a b; do
  [ $(left) -gt 30 ] && timeout $(( $(left) - 20 )) python3 -m experiments.sweep --preset $PRESET \
    --out $LOG/${TAG}_$run --until explore --no-progress > $LOG/${TAG}_$run.log 2>&1
  stamp "$TAG $run" $? | tee -a $LOG/env.log
done
python3 -m experiments.compare $LOG/${TAG}_a $LOG/${TAG}_b --out $LOG/compare_$TAG.json \
  > $LOG/compare_$TAG.log 2>&1
stamp "compare $TAG" $? | tee -a $LOG/env.log
head -20 $LOG/compare_$TAG.log
