"""The physics study's table (`experiments.physics_study`): its rows, its markdown, reading it
back for the sweep's report."""

from __future__ import annotations

import os

from experiments.store import read_json

EXPERIMENTS = ("main", "routed")  # the experiments each physics variant runs
TABLE = os.path.join("physics", "physics_study.json")  # under the sweep directory
FIGURE = "physics_study.png"  # beside the table


def grid(row: dict) -> str:
    """A row's dataset checksum as the table shows it (the first 12 digits)."""
    return (row.get("dataset_checksum") or "n/a")[:12]


def table_row(physics: str, dataset_meta: dict, world: dict, stats: dict,
              verdicts: list[dict]) -> dict:
    """What the table shows of one variant, from its fidelity report and statistics."""
    main = stats["main"]
    own_table = main["variants"]["main"]["table"]
    routed_table = stats["routed"]["variants"]["main"]["table"]
    own = {r["method"]: r["mean"] for r in own_table}
    routed = {r["method"]: r["mean"] for r in routed_table}
    latent = (main.get("regions") or {}).get("latent") or {}
    order = main.get("order")
    return {
        "physics": physics,
        "engine": dataset_meta.get("engine"),
        "dataset_checksum": dataset_meta.get("checksum"),
        "held": world.get("lifted_cups_and_cylinders_held"),
        "floor": (world.get("learnability_floor") or {}).get("mse"),
        "chaos": (world.get("chaos") or {}).get("chaos_index"),
        "own": own, "routed": routed,
        # the spread over runs of each final MSE (the figure's error bars)
        "own_std": {r["method"]: r["std"] for r in own_table},
        "routed_std": {r["method"]: r["std"] for r in routed_table},
        "latent_purity": (latent.get("purity") or {}).get("mean"),
        "lp_order": [r["region"] for r in order["ranking"]] if order else None,
        "lp_kruskal_p": order["kruskal"]["p"] if order else None,
        "claims": {v["key"]: v["holds"] for v in verdicts if v["holds"] is not None},
    }


def markdown(table: dict) -> list[str]:
    """The table as report lines."""
    from experiments import paper_numbers as paper
    from latent.regions import METHOD_NAMES

    rows = table["rows"]
    methods = list(METHOD_NAMES)
    claims = [k for k in ("main_order", "main_significance", "exploration_order")
              if any(k in r["claims"] for r in rows)]

    def num(x, f):
        return "n/a" if x is None else format(x, f)

    head = ("| physics | engine | grid | held | floor | chaos | "
            + " | ".join(f"{METHOD_NAMES[m]} own / routed" for m in methods)
            + " | LatentIM purity | LP order (LatentIM) | "
            + " | ".join(f"claim {i + 1}" for i in range(len(claims))) + " |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in rows:
        mse = " | ".join(f"{num(r['own'].get(m), '.4f')} / {num(r['routed'].get(m), '.4f')}"
                         for m in methods)
        order = ", ".join(r["lp_order"]) if r["lp_order"] else "no test"
        lines.append(
            f"| {r['physics']} | {r['engine']} | `{grid(r)}` | "
            f"{num(r['held'], '.0%')} | "
            f"{num(r['floor'], '.4f')} | {num(r['chaos'], '.4f')} | {mse} | "
            f"{num(r['latent_purity'], '.3f')} | {order} | "
            + " | ".join({True: "holds", False: "no", None: "n/a"}[r["claims"].get(k)]
                         for k in claims) + " |")
    lines += [""] + [f"Claim {i + 1}: {paper.CLAIMS[k]}." for i, k in enumerate(claims)] + [
        "", "grid: the dataset's content checksum (sha256, first 12 digits); held: lifted "
        "cups and cylinders within 15 degrees of tilt and |delta yaw|; floor: "
        "the learnability floor (cross-validated gradient boosting from the forward models' "
        "inputs to the outcome); chaos: half the mean squared outcome change when the object "
        "is displaced by 1 mm (both in the models' scaling; mjx_sim.fidelity). own / routed: "
        f"final weighted MSE, mean over {table.get('runs_per_method', '?')} runs per method, "
        "each test point scored in its own region / in "
        "the region its inputs route to."]
    return lines


def read_table(out: str) -> dict | None:
    """The study's table under the sweep directory `out`: the one at the preset's run counts,
    else the one with the most runs per method among physics/runs<N>/ (a quicker look), else
    None. The table's `folder` says which (relative to `out`)."""
    candidates = [os.path.dirname(TABLE)]
    folder = os.path.join(out, os.path.dirname(TABLE))
    if os.path.isdir(folder):
        quick = [d for d in os.listdir(folder) if d.startswith("runs") and d[4:].isdigit()]
        candidates += [os.path.join(os.path.dirname(TABLE), d)
                       for d in sorted(quick, key=lambda d: -int(d[4:]))]
    for rel in candidates:
        path = os.path.join(out, rel, os.path.basename(TABLE))
        if os.path.exists(path):
            return dict(read_json(path), folder=rel)
    return None
