"""JAX's matmul precision for the command-line entry points.

On GPUs JAX's "default" matmul precision allows TF32 (10-bit mantissas), and the arm's IK planner
then misses its targets by millimetres. The paper grid's largest IK residual on an NVIDIA H200
(2026-12-24): 1.7e-3 m from `python -m experiments.dataset --preset paper --engine mjx` at
JAX's default, 4.9e-7 m from the paper sweep's dataset stage, which runs at "highest". Every
entry point that simulates or trains therefore runs at "highest" unless told otherwise; the
dataset's metadata records the precision it was made at.
"""

from __future__ import annotations

import argparse

PRECISIONS = ("highest", "high", "default")
DEFAULT = "highest"


def add_argument(parser: argparse.ArgumentParser, default: str | None = DEFAULT,
                 help_default: str = "highest: full float32; a GPU's 'default' allows TF32"
                 ) -> None:
    """--matmul-precision on `parser`; default None leaves the choice to the caller."""
    parser.add_argument("--matmul-precision", choices=PRECISIONS, default=default,
                        help=f"jax_default_matmul_precision (default: {help_default})")


def apply(precision: str) -> str:
    """Sets jax_default_matmul_precision for every later computation; returns it."""
    import jax

    if precision not in PRECISIONS:
        raise ValueError(f"matmul precision must be one of {PRECISIONS}, got {precision!r}")
    jax.config.update("jax_default_matmul_precision", precision)
    return precision
