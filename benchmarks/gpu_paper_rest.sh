#!/bin/bash
# Second GPU call (after gpu_session.sh): the rest of the paper preset (every experiment, resumed
# from a carried results/gpu folder: dataset, CAE codes, finished experiments) up to the explore
# stage, the simulation benchmark again, then the exploration-scan variants (gpu_scan_variants.sh).
# Everything comes back as $OUT/gpu.tgz.part-* (one archive: the device returns few files).
#   BUDGET=560 [RESERVE=330: seconds kept for what follows the sweep] \
#     bash .gpu_src/benchmarks/gpu_paper_rest.sh   (results/gpu beside the repo copy)
source "$(dirname "$0")/gpu_common.sh"
LOG=../results/gpu/logs; mkdir -p $LOG
{ nvidia-smi -L; python3 -c "import jax, jaxlib; print('jax', jax.__version__, jaxlib.__version__)"; } > $LOG/env.log 2>&1
timeout $(( $(left) - ${RESERVE:-330} )) python3 -m experiments.sweep --preset paper --out ../results/gpu/sweep \
  --dataset ../results/gpu/paper.npz --until explore --no-progress > $LOG/sweep.log 2>&1
stamp sweep $? | tee -a $LOG/env.log
tail -5 $LOG/sweep.log
# the simulation benchmark again: compile now apart from plan and render in the dataset's times
timeout $(( $(left) - 25 < 170 ? $(left) - 25 : 170 )) python3 benchmarks/sim_throughput.py \
  --out $LOG/sim.json --c-interactions 512 --dataset-out ../results/gpu/paper_v2.npz \
  > $LOG/sim.log 2>&1
stamp sim $? | tee -a $LOG/env.log
# the exploration-scan variants (results/gpu/scan)
BUDGET=$(left) PACK=0 bash benchmarks/gpu_scan_variants.sh
pack_results
