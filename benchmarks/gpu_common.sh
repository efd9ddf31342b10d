# Sourced by the gpu_*.sh scripts (from their own folder): strict mode, unbuffered Python, a
# time budget of BUDGET seconds (default 560, or what the script set before sourcing), and the
# repository copy as the working directory; results/ sits beside that copy.
set -u
export PYTHONUNBUFFERED=1
T0=$(date +%s)
BUDGET=${BUDGET:-560}
left() { echo $(( BUDGET - ($(date +%s) - T0) )); }
stamp() { echo "$1 rc=$2 t=$(( $(date +%s) - T0 ))s"; }
# results/gpu back as $OUT/gpu.tgz.part-* (split under the device's 16 MB per returned file)
pack_results() { (cd .. && tar czf - results/gpu | split -b 15M - $OUT/gpu.tgz.part-); ls -la $OUT; }
cd "$(dirname "${BASH_SOURCE[0]}")/.."
