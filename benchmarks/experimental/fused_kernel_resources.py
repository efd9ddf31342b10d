"""Registers, spills and shared memory of the fused training kernel, per variant, without a GPU.

Lowers `im/fused_training.py`'s kernel for CUDA (Pallas -> Triton IR, as jax does for an sm_90
device), compiles that IR with a separately installed Triton for sm_90 and runs its ptxas with
-v. What ptxas reports (registers per thread, stack frame, spill bytes) and Triton's shared
memory are static counts: they say which variants spill and how much, not how fast they run.
The Triton and ptxas here are pip's, not the ones XLA bundles on the GPU, so the counts are
indicative of, not identical to, what the GPU machine compiles.

Needs a Python with `triton` (not a project dependency; about 290 MB):
  python3 -m venv /tmp/tv && /tmp/tv/bin/pip install triton
  python benchmarks/experimental/fused_kernel_resources.py --triton-python /tmp/tv/bin/python \
      --out results/bench/fused_kernel_resources.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import re
import subprocess
import sys
import tempfile

_BENCH = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path[:0] = [os.path.dirname(_BENCH), _BENCH]  # the repository and bench_report

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from bench_report import write_json  # noqa: E402

from im import fused_training, local_models  # noqa: E402
from im.config import ExplorationConfig  # noqa: E402

VARIANTS = {  # name -> ExplorationConfig changes
    "fused": {},
    "fused_mem": {"fused_moments_in_memory": True},
    "fused_c128": {"fused_hidden_chunk": 128},
    "fused_c128m": {"fused_moments_in_memory": True, "fused_hidden_chunk": 128},
    "fused_c64m": {"fused_moments_in_memory": True, "fused_hidden_chunk": 64},
}

# run by --triton-python: Triton IR -> PTX for sm_90 (num_warps from argv), then ptxas -v
COMPILE = r"""
import json, os, re, subprocess, sys
import triton
from triton.backends.compiler import GPUTarget
path, warps, extra = sys.argv[1], int(sys.argv[2]), sys.argv[3:]
k = triton.compile(path, target=GPUTarget("cuda", 90, 32),
                   options={"num_warps": warps, "num_stages": 1})
ptx = k.asm["ptx"]
bin_dir = os.path.join(os.path.dirname(triton.__file__), "backends", "nvidia", "bin")
ptxas = os.path.join(bin_dir, "ptxas")


def assemble(ptx):
    open(path + ".ptx", "w").write(ptx)
    return subprocess.run([ptxas, "-v", *extra, "--gpu-name", "sm_90a", path + ".ptx", "-o",
                           path + ".cubin"], capture_output=True, text=True).stderr


out = assemble(ptx)
newest = re.search(r"Unsupported \.version \S+; current version is '([\d.]+)'", out)
if newest:  # pip's Triton may emit a newer PTX ISA than its bundled ptxas reads; the kernel
    # uses nothing newer, so the header is lowered to what this ptxas supports
    out = assemble(re.sub(r"^\.version \S+", f".version {newest.group(1)}", ptx, flags=re.M))
release = re.search(r"release \S+", subprocess.run([ptxas, "--version"], capture_output=True,
                                                     text=True).stdout)
print(json.dumps({"shared_bytes": k.metadata.shared, "ptxas": out,
                  "triton": triton.__version__, "ptxas_release": release.group(0)}))
"""


def triton_ir(changes: dict, precision: str) -> str:
    """The kernel's Triton IR (text) as lowered for CUDA at the paper's sizes."""
    import jax._src.pallas.triton.pallas_call_registration as registration

    captured = []
    lower = registration.lowering.lower_jaxpr_to_triton_module

    def capture(*args, **kwargs):
        result = lower(*args, **kwargs)
        captured.append(result.module.operation.get_asm(enable_debug_info=False))
        return result

    cfg = dataclasses.replace(ExplorationConfig(), train_kernel="fused", **changes)
    init, _, _, _ = local_models.make_local_models(
        dataclasses.replace(cfg, train_kernel="xla"), 13, 5)
    train = fused_training.make_fused_train(cfg, 13, 5, interpret=False)
    runs = 2
    keys = jax.random.split(jax.random.key(0), runs)
    params, opt = jax.vmap(init)(keys)
    x, y = jnp.zeros((46656, 13)), jnp.zeros((46656, 5))
    fn = jax.jit(jax.vmap(lambda p, o, r, b, c, k: train(p, o, r, x, y, b, c, k, cfg.epochs)))
    registration.lowering.lower_jaxpr_to_triton_module = capture
    try:
        with jax.default_matmul_precision(precision):
            jax.export.export(fn, platforms=["cuda"], disabled_checks=[
                jax.export.DisabledSafetyCheck.custom_call("__gpu$xla.gpu.triton")])(
                params, opt, jnp.zeros(runs, jnp.int32),
                jnp.zeros((runs, cfg.buffer_size), jnp.int32), jnp.full(runs, 3200, jnp.int32),
                keys)
    finally:
        registration.lowering.lower_jaxpr_to_triton_module = lower
    (text,) = captured
    return text


def parse_ptxas(text: str) -> dict:
    def number(pattern):
        m = re.search(pattern, text)
        return int(m.group(1)) if m else None

    return {"registers": number(r"Used (\d+) registers"),
            "stack_frame_bytes": number(r"(\d+) bytes stack frame"),
            "spill_store_bytes": number(r"(\d+) bytes spill stores"),
            "spill_load_bytes": number(r"(\d+) bytes spill loads")}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--triton-python", required=True,
                        help="a Python interpreter that can import triton")
    parser.add_argument("--variants", nargs="+", choices=tuple(VARIANTS), default=list(VARIANTS))
    parser.add_argument("--warps", type=int, nargs="+", default=[8, 16])
    parser.add_argument("--precisions", nargs="+", default=["default", "highest"],
                        choices=("default", "highest"),
                        help="matmul precision: default (TF32 in the kernel) or highest (IEEE)")
    parser.add_argument("--ptxas-options", nargs="*", default=[],
                        help="extra ptxas options, e.g. -O1 (XLA runs ptxas at its default -O3)")
    parser.add_argument("--out", default="results/bench/fused_kernel_resources.json")
    args = parser.parse_args(argv)
    rows = []
    print(f"{'variant':>12} {'precision':>9} {'warps':>5} {'shared KB':>9} {'regs':>5} "
          f"{'stack B':>7} {'spill st B':>10} {'spill ld B':>10}")
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.variants:
            for precision in args.precisions:
                path = os.path.join(tmp, f"{name}_{precision}.ttir")
                with open(path, "w") as f:
                    f.write(triton_ir(VARIANTS[name], precision))
                for warps in args.warps:
                    done = subprocess.run([args.triton_python, "-c", COMPILE, path, str(warps),
                                           *args.ptxas_options],
                                          capture_output=True, text=True)
                    if done.returncode:
                        rows.append({"variant": name, "precision": precision, "warps": warps,
                                     "error": done.stderr[-2000:]})
                        print(f"{name:>12} {precision:>9} {warps:>5} failed: "
                              f"{done.stderr.strip().splitlines()[-1:]}")
                        continue
                    info = json.loads(done.stdout.strip().splitlines()[-1])
                    if "Used" not in info["ptxas"]:  # ptxas refused the PTX
                        rows.append({"variant": name, "precision": precision, "warps": warps,
                                     "error": info["ptxas"][-2000:]})
                        print(f"{name:>12} {precision:>9} {warps:>5} ptxas failed: "
                              f"{info['ptxas'].strip()[-200:]}")
                        continue
                    row = {"variant": name, "precision": precision, "warps": warps,
                           "ptxas_options": args.ptxas_options,
                           "shared_bytes": info["shared_bytes"], **parse_ptxas(info["ptxas"]),
                           "triton": info["triton"], "ptxas": info["ptxas_release"]}
                    rows.append(row)
                    print(f"{name:>12} {precision:>9} {warps:>5} "
                          f"{row['shared_bytes'] / 1024:>9.0f} {row['registers']:>5} "
                          f"{row['stack_frame_bytes']:>7} {row['spill_store_bytes']:>10} "
                          f"{row['spill_load_bytes']:>10}")
                    write_json({"target": "sm_90a", "rows": rows}, args.out)
    write_json({"target": "sm_90a", "rows": rows}, args.out)


if __name__ == "__main__":
    main()
