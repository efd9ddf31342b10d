#!/bin/bash
# The exploration-scan benchmark (200 runs x 400 steps, paper sizes) in several variants, each its
# own process beside the sequential reference: the training loop as one fused Pallas kernel
# (im/fused_training.py), at the sweep's precision (highest) and with TF32; the XLA loop at the
# sweep's precision; 4 minibatch updates per loop iteration; XLA command buffers (CUDA graphs) for
# while loops and conditionals; both levers together. Results under results/gpu/scan/.
#   TIME_LIMIT=300 bash benchmarks/gpu_scan_variants.sh
source "$(dirname "$0")/gpu_common.sh"
LOG=results/gpu/scan; mkdir -p $LOG
{ nvidia-smi -L; python3 -c "import jax, jaxlib; print('jax', jax.__version__, jaxlib.__version__)"; } > $LOG/env.log 2>&1
G="--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL"
# each beside its own sequential reference (one run, a few seconds), so every ratio is of one process
declare -A VARIANTS=(
  [fused_tf32_c64m]="--reference-runs 1 --train-kernel fused --fused-hidden-chunk 64 --fused-moments-in-memory --matmul-precision default|"
  [fused_tf32_c64m_w4]="--reference-runs 1 --train-kernel fused --fused-hidden-chunk 64 --fused-moments-in-memory --fused-num-warps 4 --matmul-precision default|"
  [fused]="--reference-runs 1 --train-kernel fused|"
  [fused_tf32]="--reference-runs 1 --train-kernel fused --matmul-precision default|"
  [fused_tf32_c128]="--reference-runs 1 --train-kernel fused --fused-hidden-chunk 128 --matmul-precision default|"
  [highest]="--reference-runs 1|"
  [unroll4]="--reference-runs 1 --minibatches-per-iteration 4|"
  [graphs_while]="--reference-runs 1|$G"
  [unroll4_graphs]="--reference-runs 1 --minibatches-per-iteration 4|$G"
)
# order (ORDER overrides): the fused kernel with TF32 (121x on an H100, 2026-12-15) and the
# sweep's XLA baseline first, then the hidden layer in chunks of 128, the XLA levers together and
# each alone, the fused kernel at full float32, then the fused variants measured slower (chunks
# of 64 with Adam's moments in memory; that at 4 warps)
for name in ${ORDER:-fused_tf32 highest fused_tf32_c128 unroll4_graphs graphs_while unroll4 fused \
    fused_tf32_c64m fused_tf32_c64m_w4}; do
  v=${VARIANTS[$name]}
  if [ $(left) -le 45 ]; then echo "scan $name skipped: $(left) s left" | tee -a $LOG/env.log; continue; fi
  XLA_FLAGS="${v#*|}" timeout $(( $(left) - 15 < ${VARIANT_S:-90} ? $(left) - 15 : ${VARIANT_S:-90} )) \
    python3 benchmarks/exploration_scan.py --runs 200 --steps 400 ${v%%|*} \
    --out $LOG/scan_$name.json > $LOG/scan_$name.log 2>&1
  stamp "scan $name" $? | tee -a $LOG/env.log
  tail -3 $LOG/scan_$name.log
done
