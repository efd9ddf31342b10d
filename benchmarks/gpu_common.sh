# Sourced by the gpu_*.sh scripts: strict mode, unbuffered Python, a time limit of TIME_LIMIT
# seconds for the whole script (default 560, or what the script set before sourcing; `left`
# says what remains, `stamp` logs a step's exit status and elapsed time), and the repository
# root as the working directory. Results go under results/gpu/ (ignored by git).
set -u
export PYTHONUNBUFFERED=1
T0=$(date +%s)
TIME_LIMIT=${TIME_LIMIT:-560}
left() { echo $(( TIME_LIMIT - ($(date +%s) - T0) )); }
stamp() { echo "$1 rc=$2 t=$(( $(date +%s) - T0 ))s"; }
cd "$(dirname "${BASH_SOURCE[0]}")/.."
