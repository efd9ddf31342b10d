#!/bin/bash
# One GPU call: the whole paper preset from scratch (dataset simulated inside the sweep at the
# preset's matmul precision, CAE, regions, every experiment's exploration), timed end to end,
# and, when pingouin is importable (carry its wheels in .whl), statistics, figures and report;
# without it, up to the explore stage, and statistics and figures follow on a CPU. The sweep folder
# comes back as $OUT/gpu.tgz.part-*, without the CAE checkpoint (too large to carry back in); if
# BUDGET runs out first, carry results/gpu back in and run this again: the sweep resumes.
#   BUDGET=560 bash .gpu_src/benchmarks/gpu_paper_full.sh   (results/gpu beside the repo copy)
# Then, on the CPU: cat gpu.tgz.part-* | tar xz;
#   python -m experiments.sweep --preset paper --out results/gpu/paper
source "$(dirname "$0")/gpu_common.sh"
mkdir -p ../results/gpu/logs
LOG=../results/gpu/logs/paper_full.log
{ nvidia-smi -L; python3 -c "import jax; print('jax', jax.__version__)"
  # what the statistics stage would need here (pingouin and its dependencies), for later calls
  for m in pingouin pandas statsmodels seaborn matplotlib scipy tabulate pandas_flavor; do
    python3 -c "import $m; print('$m', getattr($m, '__version__', '?'))" 2>/dev/null || echo "$m missing"
  done; } >> $LOG 2>&1
# with pingouin carried in (.whl), statistics, figures and the report run here too
UNTIL="--until explore"; python3 -c "import pingouin" 2>/dev/null && UNTIL=""
timeout $(( $(left) - 25 )) python3 -m experiments.sweep --preset paper \
  --out ../results/gpu/paper $UNTIL --no-progress >> $LOG 2>&1
stamp sweep $? | tee -a $LOG
tail -4 $LOG
rm -rf ../results/gpu/paper/cae/checkpoint
# time left over: the exploration-scan variants (issue 4's levers)
[ $(left) -gt 120 ] && BUDGET=$(( $(left) - 20 )) PACK=0 bash benchmarks/gpu_scan_variants.sh
pack_results
