#!/bin/bash
# One GPU call: the exploration-scan benchmark (200 runs x 400 steps, paper sizes) in several
# variants, each its own process beside the sequential reference: the training loop as one fused
# Pallas kernel (im/fused_training.py), at the sweep's precision (highest) and with TF32; the
# XLA loop at the sweep's precision; 4 minibatch updates per loop iteration; XLA command buffers
# (CUDA graphs) for while loops and conditionals; both levers together. Back as
# $OUT/gpu.tgz.part-*.
#   BUDGET=300 bash .gpu_src/benchmarks/gpu_scan_variants.sh   (results/gpu beside the repo copy)
# PACK=0: leave the packing to a calling script.
source "$(dirname "$0")/gpu_common.sh"
LOG=../results/gpu/scan; mkdir -p $LOG
{ nvidia-smi -L; python3 -c "import jax, jaxlib; print('jax', jax.__version__, jaxlib.__version__)"; } > $LOG/env.log 2>&1
G="--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL"
# each beside its own sequential reference (one run, a few seconds), so every ratio is of one process
declare -A VARIANTS=(
  [fused_tf32_c64m]="--reference-runs 1 --train-kernel fused --fused-hidden-chunk 64 --fused-moments-in-memory --matmul-precision default|"
  [fused_tf32_c64m_w4]="--reference-runs 1 --train-kernel fused --fused-hidden-chunk 64 --fused-moments-in-memory --fused-num-warps 4 --matmul-precision default|"
  [fused]="--reference-runs 1 --train-kernel fused|"
  [fused_tf32]="--reference-runs 1 --train-kernel fused --matmul-precision default|"
  [highest]="--reference-runs 1|"
  [unroll4]="--reference-runs 1 --minibatches-per-iteration 4|"
  [graphs_while]="--reference-runs 1|$G"
  [unroll4_graphs]="--reference-runs 1 --minibatches-per-iteration 4|$G"
)
# most telling first: the fused kernel with TF32 (chunked, moments in memory: the fewest spills
# in ptxas' static counts, see README), then as is, at 4 warps (two programs per SM: 200 runs
# in one wave on 132 SMs), the XLA baseline, the fused kernel at full
# float32, both XLA levers together, then each alone (ORDER overrides)
for name in ${ORDER:-fused_tf32_c64m fused_tf32 fused_tf32_c64m_w4 highest fused unroll4_graphs unroll4 graphs_while}; do
  v=${VARIANTS[$name]}
  [ $(left) -gt 45 ] && XLA_FLAGS="${v#*|}" timeout $(( $(left) - 15 < 70 ? $(left) - 15 : 70 )) \
    python3 benchmarks/exploration_scan.py --runs 200 --steps 400 ${v%%|*} \
    --out $LOG/scan_$name.json > $LOG/scan_$name.log 2>&1
  stamp "scan $name" $? | tee -a $LOG/env.log
  tail -3 $LOG/scan_$name.log
done
[ "${PACK:-1}" = 1 ] && pack_results
