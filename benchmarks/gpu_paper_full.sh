#!/bin/bash
# The whole paper preset from scratch (dataset simulated inside the sweep at the preset's matmul
# precision, CAE, regions, every experiment's exploration), timed end to end, and, when pingouin
# is importable, statistics, figures and report; without it, up to the explore stage (statistics
# and figures then follow on any machine with pingouin). The sweep goes to results/gpu/paper; when
# TIME_LIMIT runs out first, run this again: the sweep resumes. Then the exploration-scan
# variants (gpu_scan_variants.sh) with the time left.
#   TIME_LIMIT=560 bash benchmarks/gpu_paper_full.sh
#   python -m experiments.sweep --preset paper --out results/gpu/paper   (the rest, elsewhere)
source "$(dirname "$0")/gpu_common.sh"
mkdir -p results/gpu/logs
LOG=results/gpu/logs/paper_full.log
{ nvidia-smi -L; python3 -c "import jax; print('jax', jax.__version__)"
  # what the statistics stage needs (pingouin and its dependencies)
  for m in pingouin pandas statsmodels seaborn matplotlib scipy tabulate pandas_flavor; do
    python3 -c "import $m; print('$m', getattr($m, '__version__', '?'))" 2>/dev/null || echo "$m missing"
  done; } >> $LOG 2>&1
# with pingouin installed, statistics, figures and the report run here too
UNTIL="--until explore"; python3 -c "import pingouin" 2>/dev/null && UNTIL=""
timeout $(( $(left) - 25 )) python3 -m experiments.sweep --preset paper \
  --out results/gpu/paper $UNTIL --no-progress >> $LOG 2>&1
stamp sweep $? | tee -a $LOG
tail -4 $LOG
# time left over: the exploration-scan variants
[ $(left) -gt 120 ] && TIME_LIMIT=$(( $(left) - 20 )) bash benchmarks/gpu_scan_variants.sh
