"""Shared by the benchmark scripts (run as scripts, so imported by name): the precision flag, the
quoted device peaks, the local models' training inputs, and writing a report as JSON."""

from mjx_sim import precision


def add_precision_arg(parser) -> None:
    """--matmul-precision, default "highest" like the sweep's preset (full float32 matmuls; a
    GPU's "default" allows TF32), so that benchmarks time what the sweep runs."""
    precision.add_argument(parser, help_default="highest, as the sweep")


def apply_precision(args) -> str:
    """Sets jax_default_matmul_precision from the parsed args; returns it for the report."""
    return precision.apply(args.matmul_precision)


# Dense peaks from NVIDIA's SXM datasheets (TFLOP/s): full float32 on the CUDA cores for
# "highest", TF32 tensor cores for "default" (the datasheets' 989 is with 2:4 sparsity, halved
# here). Quoted, not measured; other devices or precisions give None unless --peak-tflops is set.
DATASHEET_PEAK_TFLOPS = {
    "NVIDIA H100 80GB HBM3": {"highest": 67.0, "default": 494.5},
    "NVIDIA H200": {"highest": 67.0, "default": 494.5},
}


def datasheet_peak_tflops(device_kind: str, precision: str):
    """The quoted dense matmul peak for this device and matmul precision, or None."""
    return DATASHEET_PEAK_TFLOPS.get(device_kind, {}).get(precision)


def training_inputs(runs: int, count: int, pool_size: int, cap: int, counts_kind: str = "same"):
    """(buffers [runs, cap] of pool rows, counts [runs], keys [runs]) for `local_models.train`
    under vmap, the same in update_cost.py and tf32_divergence.py so that their trained
    parameters compare. counts_kind "same": every run `count`; "ragged": uniform in
    [count / 2, count]; "shared" is "same" (the caller passes one count unbatched)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    rng = np.random.default_rng(0)
    buffers = jnp.asarray(rng.integers(0, pool_size, (runs, cap)), jnp.int32)
    counts = (rng.integers(count // 2, count + 1, runs) if counts_kind == "ragged"
              else np.full(runs, count)).astype(np.int32)
    return buffers, counts, jax.random.split(jax.random.key(0), runs)


def peak_device_bytes():
    """The process's peak device memory so far (None where the backend does not track it, e.g.
    CPU). JAX cannot reset the peak, so a benchmark reads it after each phase."""
    import jax

    stats = jax.local_devices()[0].memory_stats() or {}
    return stats.get("peak_bytes_in_use")


def write_json(report: dict, path: str) -> None:
    report.setdefault("peak_device_bytes", peak_device_bytes())
    from mjx_sim import files

    files.write_json(path, report)
    print(f"wrote {path}")
