"""Generate the interaction dataset: `python -m experiments.dataset --preset smoke --out PATH`."""

from __future__ import annotations

import argparse
import dataclasses
import shutil
import sys
import time

from mjx_sim import compile_cache, dataset, physics, precision, xla_flags


def main(argv=None) -> int:
    xla_flags.set_cpu_flags()  # MJX on a CPU: before jax's first computation
    parser = argparse.ArgumentParser(
        prog="python -m experiments.dataset",
        description="Simulate the reach-and-enclose interaction grid and write one .npz file. "
                    "The simulated rows are saved as they come in OUT.partial/ (removed at the "
                    "end): after a crash the same command simulates only the rest.")
    parser.add_argument("--preset", choices=sorted(dataset.PRESETS), default="smoke",
                        help="grid size: " + " or ".join(
                            f"{name} ({len(dataset.grid(cfg)[0]):,} interactions)"
                            for name, cfg in sorted(dataset.PRESETS.items())))
    parser.add_argument("--out", required=True, help="output .npz path")
    parser.add_argument("--engine", choices=("auto", "mjx", "c"), default=None,
                        help="physics engine (default 'auto': mjx on an accelerator, c on CPU)")
    parser.add_argument("--seed", type=int, default=None, help="placement-noise seed")
    parser.add_argument("--batch-size", type=int, default=None, help="interactions per MJX call")
    parser.add_argument("--physics", choices=list(physics.VARIANTS), default=None,
                        help=f"physics variant (default {physics.DEFAULT}; see mjx_sim.physics)")
    parser.add_argument("--sample", type=int, default=None,
                        help="simulate only this many randomly drawn rows of the grid")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    precision.add_argument(parser, help_default="highest, as the sweep's presets; a GPU's "
                           "'default' allows TF32, and the IK planner then misses by millimetres")
    compile_cache.add_arguments(parser)
    args = parser.parse_args(argv)

    cfg = dataset.PRESETS[args.preset]
    overrides = {k: v for k, v in (("engine", args.engine), ("seed", args.seed),
                                   ("batch_size", args.batch_size), ("physics", args.physics),
                                   ("sample", args.sample)) if v is not None}
    try:
        cfg = dataclasses.replace(cfg, **overrides)
    except ValueError as e:
        parser.error(str(e))
    compile_cache.from_args(args)
    precision.apply(args.matmul_precision)
    t0 = time.perf_counter()
    # the simulated rows are saved as they come beside the output, so that the same command
    # after a crash simulates only the rest
    partial = f"{args.out}.partial"
    data = dataset.generate(dataset.StageConfigs.for_dataset(cfg), progress=not args.no_progress,
                            checkpoint=partial)
    checksum = dataset.save(data, args.out)
    shutil.rmtree(partial, ignore_errors=True)
    print(f"wrote {args.out} ({len(data)} interactions, sha256 {checksum[:12]}) "
          f"in {time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
