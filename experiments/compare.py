"""Did a rerun reproduce? Every array of two sweep directories, compared bit for bit.

  python -m experiments.compare results/run_a results/run_b [--out compare.json]

Compares the arrays of every `.npz` the two directories share (datasets, CAE codes, region
labels, explorations), lists files present in only one, and for arrays that differ gives the
largest absolute and relative difference. A dataset's `metadata` entry (stage times, package
versions) is compared but only listed: it differs between any two runs. Exit status 0 when
every shared array is bit-identical (NaN equal to NaN) and no file is missing from either side,
1 otherwise.
"""

from __future__ import annotations

import argparse
import os

import numpy as np

from experiments.store import read_npz, write_json

# entries that describe how a file was made (stage times, dates) rather than results: they
# differ between any two runs, so they are listed apart and do not count against "identical"
DESCRIPTIVE = ("metadata",)


def _npz_files(root: str) -> set[str]:
    found = set()
    for folder, _, files in os.walk(root):
        for f in files:
            if f.endswith(".npz"):
                found.add(os.path.relpath(os.path.join(folder, f), root))
    return found


def _difference(a: np.ndarray, b: np.ndarray) -> dict:
    if a.shape != b.shape or a.dtype != b.dtype:
        return {"shape": [list(a.shape), list(b.shape)], "dtype": [str(a.dtype), str(b.dtype)]}
    if not np.issubdtype(a.dtype, np.number):
        return {"differing": int(np.sum(a != b))}
    x, y = a.astype(np.float64), b.astype(np.float64)
    both = np.isfinite(x) & np.isfinite(y)
    diff = np.abs(x - y)[both]
    rel = diff / np.maximum(np.abs(x[both]), 1e-30)
    return {"differing": int(np.sum(~((x == y) | (np.isnan(x) & np.isnan(y))))),
            "of": int(a.size),
            "max_abs": float(diff.max()) if diff.size else None,
            "max_rel": float(rel.max()) if rel.size else None}


def compare_dirs(a: str, b: str) -> dict:
    """{"identical": bool, "only_in_a": [...], "only_in_b": [...], "arrays": n compared,
    "differ": {"file:key": difference}}."""
    for d in (a, b):
        if not os.path.isdir(d):
            raise FileNotFoundError(f"not a directory: {d}")
    fa, fb = _npz_files(a), _npz_files(b)
    differ, notes, n = {}, [], 0
    for f in sorted(fa & fb):
        xa, xb = read_npz(os.path.join(a, f)), read_npz(os.path.join(b, f))
        for k in sorted(xa.keys() | xb.keys()):
            if k not in xa or k not in xb:
                differ[f"{f}:{k}"] = {"missing_in": "a" if k not in xa else "b"}
                continue
            if k in DESCRIPTIVE:
                if not np.array_equal(xa[k], xb[k]):
                    notes.append(f"{f}:{k}")
                continue
            n += 1
            if not np.array_equal(xa[k], xb[k], equal_nan=np.issubdtype(xa[k].dtype,
                                                                        np.inexact)):
                differ[f"{f}:{k}"] = _difference(xa[k], xb[k])
    only_a, only_b = sorted(fa - fb), sorted(fb - fa)
    return {"identical": not differ and not only_a and not only_b, "files": len(fa & fb),
            "arrays": n, "only_in_a": only_a, "only_in_b": only_b, "differ": differ,
            "descriptive_differ": notes}


def format_comparison(r: dict) -> str:
    head = (f"{r['arrays']} arrays in {r['files']} shared files: "
            + ("all bit-identical" if not r["differ"] else f"{len(r['differ'])} differ"))
    lines = [head]
    for name, d in r["differ"].items():
        if "max_rel" in d:
            lines.append(f"  {name}: {d['differing']} of {d['of']} values differ, max abs "
                         f"{d['max_abs']:.3g}, max rel {d['max_rel']:.3g}")
        else:
            lines.append(f"  {name}: {d}")
    if r["descriptive_differ"]:
        lines.append("descriptive entries differ (not counted): "
                     + ", ".join(r["descriptive_differ"]))
    for side in ("a", "b"):
        if r[f"only_in_{side}"]:
            lines.append(f"only in {side}: {', '.join(r[f'only_in_{side}'])}")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("a", help="a sweep directory")
    parser.add_argument("b", help="another sweep directory (for example a rerun)")
    parser.add_argument("--out", default=None, help="also write the comparison as JSON here")
    args = parser.parse_args(argv)
    try:
        r = compare_dirs(args.a, args.b)
    except (OSError, ValueError) as e:
        parser.exit(2, f"error: {e}\n")
    print(format_comparison(r))
    if args.out:
        write_json(args.out, r)
    return 0 if r["identical"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
