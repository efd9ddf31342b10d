"""The benchmark runner.

    python -m benchmarks list
    python -m benchmarks run SUITE... --out DIR [--time-limit S] [--size auto|cpu|gpu]
    python -m benchmarks report [RUN_DIR ...] [--doc docs/performance.md] [--summary JSON]
                                [--check]

`run` runs each suite's commands in their own processes under one time limit and writes
DIR/<suite>.json (the measurements), DIR/<suite>.log (their output) and DIR/run.json (device,
date, commit, each command with its exit status and seconds; rewritten after every command, so
an interrupted run keeps what finished). `all` is every suite but the experimental ones.
`report` renders the tables between the markers in docs/performance.md from the run
directories (default: every results/paper/bench/*/run.json) and writes the paper suite's newest
measurement per device (cold and warm wall seconds, each stage's compile and run seconds) to
results/paper/bench/paper_suite.json; `--check` only says whether both are up to date (exit 1
if not).
"""

import sys

from benchmarks.runner import main

sys.exit(main())
