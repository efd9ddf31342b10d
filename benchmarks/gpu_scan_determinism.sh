#!/bin/bash
# The exploration-scan variants (gpu_scan_variants.sh, each beside its reference), then the
# minibatch loop's cost by run count (update_cost.py, UPDATE_S seconds, 0: skip), then the smoke
# preset twice and compared bit for bit (gpu_determinism.sh). PRESETS="tiny tiny:det smoke": the
# seconds-long checks first; ":det" runs that preset with XLA's deterministic GPU ops
# (gpu_determinism.sh MODE=det). Results under results/gpu/.
#   TIME_LIMIT=480 bash benchmarks/gpu_scan_determinism.sh
source "$(dirname "$0")/gpu_common.sh"
DET_S=${DET_S:-220}  # kept for the determinism runs
UPDATE_S=${UPDATE_S:-60}  # kept for update_cost.py (0: skip it)
TIME_LIMIT=$(( $(left) - DET_S - UPDATE_S )) bash benchmarks/gpu_scan_variants.sh
# where the scan's time per update goes: the minibatch loop alone at 200, 1 and 25 runs
if [ "$UPDATE_S" -gt 0 ] && [ $(left) -gt $(( UPDATE_S + 10 )) ]; then
  mkdir -p results/gpu/scan
  # TF32 (the kernel's full-float32 matmuls compile badly: README, Performance)
  timeout $UPDATE_S python3 benchmarks/update_cost.py --runs 200 1 25 --matmul-precision default \
    --variants ${UPDATE_VARIANTS:-fused adam adam_f32 fused_c128 fused_ragged fused_c64m fused_mem \
    fused_w16 fused_w4 fused_c64m_w4 ragged unroll4 shared sgd} \
    --out results/gpu/scan/update_cost.json > results/gpu/scan/update_cost.log 2>&1
  stamp "update_cost" $? | tee -a results/gpu/scan/env.log; grep -v "^wrote" results/gpu/scan/update_cost.log | tail -17
fi
# PRESETS: the determinism checks in turn, each with what is left then (default smoke)
for check in ${PRESETS:-smoke}; do
  preset=${check%%:*}; mode=; [ "$check" != "$preset" ] && mode=${check#*:}
  [ $(left) -gt 40 ] && PRESET=$preset MODE=$mode TIME_LIMIT=$(( $(left) - 10 )) \
    bash benchmarks/gpu_determinism.sh
done
