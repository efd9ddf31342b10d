#!/bin/bash
# One GPU call: the paper preset's `routed` experiment on the GPU, in a copy of the carried H100
# paper run (results/gpu/paper: dataset, CAE codes, regions, main's runs), so that its runs
# repeat main's exactly (same key stream; on an H100, as main's ran, the same rounding too) and
# the two compare run by run. Only the new routed experiment comes back, as $OUT/gpu.tgz.part-*
# (results/gpu/paper_routed/...). Not yet run.
#   carry results/gpu/paper; BUDGET=200 bash .gpu_src/benchmarks/gpu_routed.sh
source "$(dirname "$0")/gpu_common.sh"
D=../results/gpu/paper_routed
rm -rf $D && cp -r ../results/gpu/paper $D && rm -rf $D/experiments/routed $D/statistics \
  $D/figures $D/report.md || exit 1
{ nvidia-smi -L; python3 -c "import jax, jaxlib; print('jax', jax.__version__, jaxlib.__version__)"; } > $D/env.log 2>&1
timeout $(( $(left) - 15 )) python3 -m experiments.sweep --preset paper --out $D --only routed \
  --until explore --no-progress > $D/sweep.log 2>&1
stamp "routed" $? | tee -a $D/env.log
tail -5 $D/sweep.log
(cd .. && tar czf - results/gpu/paper_routed/experiments/routed results/gpu/paper_routed/*.log \
  results/gpu/paper_routed/timings.json | split -b 15M - $OUT/gpu.tgz.part-); ls -la $OUT
