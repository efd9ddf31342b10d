"""How far two datasets of the same grid agree (MJX against C MuJoCo, or two devices).

Single interactions of contact-rich pushes are chaotic, so agreement is judged on what the
regions depend on: lifted fractions per object type x gripper state, invalid counts, the share
of interactions with the same lifted flag, and the spread of outcome differences.

  python -m mjx_sim.parity results/gpu/paper/dataset/dataset.npz results/paper_cpu/dataset.npz \
      --out results/parity.json
"""

from __future__ import annotations

import argparse

import numpy as np

from mjx_sim import dataset as dataset_mod
from mjx_sim import files

OUTCOME_NAMES = ("dx", "dy", "dz", "sin_dyaw", "cos_dyaw")


def _fractions(data: dataset_mod.Dataset) -> dict:
    """dataset.lifted_fractions keyed "type/gripper" (JSON keys)."""
    return {f"{t}/{g}": v for (t, g), v in dataset_mod.lifted_fractions(data).items()}


def agreement(a: dataset_mod.Dataset, b: dataset_mod.Dataset) -> dict:
    """Agreement of two datasets of the same interactions (same grid, same order)."""
    if len(a) != len(b):
        raise ValueError(f"datasets differ in length: {len(a)} vs {len(b)} interactions")
    same = ("object_type", "gripper", "object_index")
    for field in same:
        if not np.array_equal(getattr(a, field), getattr(b, field)):
            raise ValueError(f"datasets are not of the same grid: {field} differs")
    if not np.allclose(a.action, b.action, atol=1e-6):
        raise ValueError("datasets are not of the same grid: actions differ")
    fa, fb = _fractions(a), _fractions(b)
    gaps = {k: abs(fa[k] - fb[k]) for k in fa if fa[k] is not None and fb[k] is not None}
    both = a.valid & b.valid
    diff = np.abs(a.outcome[both] - b.outcome[both])
    return {
        "n": len(a),
        "engines": [a.metadata.get("engine"), b.metadata.get("engine")],
        # MJX datasets: "unique" (mjx_sim.mjx_contacts); None for C MuJoCo and for MJX files
        # without the field, which were made with MJX's own repeated contacts
        "mjx_contacts": [a.metadata.get("mjx_contacts"), b.metadata.get("mjx_contacts")],
        "devices": [a.metadata.get("device"), b.metadata.get("device")],
        "invalid": [int((~a.valid).sum()), int((~b.valid).sum())],
        "valid_in_both": int(both.sum()),
        "lifted_fraction": {"a": fa, "b": fb},
        "max_lifted_fraction_gap": max(gaps.values()) if gaps else None,
        "largest_gap": max(gaps, key=gaps.get) if gaps else None,
        "same_lifted_flag": float(np.mean(a.lifted[both] == b.lifted[both])) if both.any()
        else None,
        "outcome_abs_diff_median": dict(zip(OUTCOME_NAMES, np.median(diff, 0).tolist(),
                                            strict=True)) if both.any() else None,
        "outcome_abs_diff_p90": dict(zip(OUTCOME_NAMES, np.quantile(diff, 0.9, 0).tolist(),
                                         strict=True)) if both.any() else None,
    }


def format_agreement(r: dict) -> str:
    contacts = r.get("mjx_contacts") or [None, None]  # a report read from JSON may lack it
    engines = [f"{e} ({c} contacts)" if c else f"{e}"
               for e, c in zip(r["engines"], contacts, strict=True)]
    lines = [f"{r['n']} interactions: engines {engines[0]} / {engines[1]} on "
             f"{r['devices'][0]} / {r['devices'][1]}",
             f"invalid: {r['invalid'][0]} / {r['invalid'][1]}; valid in both {r['valid_in_both']}",
             "lifted fraction (a / b):"]
    for k, va in r["lifted_fraction"]["a"].items():
        vb = r["lifted_fraction"]["b"][k]
        lines.append(f"  {k:<20} {va if va is None else f'{va:.3f}'} / "
                     f"{vb if vb is None else f'{vb:.3f}'}")
    if r["max_lifted_fraction_gap"] is not None:
        lines.append(f"largest gap {r['max_lifted_fraction_gap']:.3f} ({r['largest_gap']})")
    if r["same_lifted_flag"] is not None:
        lines.append(f"same lifted flag: {r['same_lifted_flag']:.3f} of interactions valid in both")
        lines.append("median |outcome difference|: " + ", ".join(
            f"{k} {v:.4f}" for k, v in r["outcome_abs_diff_median"].items()))
    return "\n".join(lines)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("a", help="dataset file (npz from experiments.dataset or a sweep)")
    parser.add_argument("b", help="the other dataset file, of the same grid")
    parser.add_argument("--out", default=None, help="also write the agreement as JSON here")
    args = parser.parse_args(argv)
    try:
        r = agreement(dataset_mod.load(args.a), dataset_mod.load(args.b))
    except (ValueError, OSError) as e:
        parser.exit(2, f"error: {e}\n")
    print(format_agreement(r))
    if args.out:
        files.write_json(args.out, r)


if __name__ == "__main__":
    main()
