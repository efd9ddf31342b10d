#!/bin/bash
# One GPU call for what the paper run left unmeasured: the exploration-scan variants
# (gpu_scan_variants.sh, issue 4's levers, each beside its reference and executed twice), then
# the smoke preset twice and compared bit for bit (gpu_determinism.sh). Back as
# $OUT/gpu.tgz.part-*. PRESETS="tiny tiny:det smoke": the seconds-long checks first; ":det" runs
# that preset with XLA's deterministic GPU ops (gpu_determinism.sh MODE=det).
#   BUDGET=480 bash .gpu_src/benchmarks/gpu_scan_determinism.sh   (results/gpu beside the repo copy)
source "$(dirname "$0")/gpu_common.sh"
DET_S=${DET_S:-220}  # kept for the determinism runs
BUDGET=$(( $(left) - DET_S )) PACK=0 bash benchmarks/gpu_scan_variants.sh
# PRESETS: the determinism checks in turn, each with what is left then (default smoke)
for check in ${PRESETS:-smoke}; do
  preset=${check%%:*}; mode=; [ "$check" != "$preset" ] && mode=${check#*:}
  [ $(left) -gt 40 ] && PRESET=$preset MODE=$mode BUDGET=$(( $(left) - 10 )) PACK=0 \
    bash benchmarks/gpu_determinism.sh
done
pack_results
