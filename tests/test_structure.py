"""The package layering: mjx_sim < latent < im < experiments < benchmarks, imports flow one way
and no module imports itself back through others (function-level imports included)."""

import ast
import os

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
LAYERS = ("mjx_sim", "latent", "im", "experiments", "benchmarks")


def module_imports() -> dict[str, set[str]]:
    """{module: project modules it imports anywhere in its file}."""
    modules = {}
    for package in LAYERS:
        for dirpath, _, files in os.walk(os.path.join(ROOT, package)):
            for fn in files:
                if fn.endswith(".py"):
                    path = os.path.join(dirpath, fn)
                    rel = os.path.relpath(path, ROOT)[:-3].replace(os.sep, ".")
                    modules[rel.removesuffix(".__init__")] = path
    graph = {}
    for name, path in modules.items():
        with open(path) as f:
            tree = ast.parse(f.read(), path)
        found = set()
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                # `from pkg import mod` imports pkg.mod where that is a module
                targets = [f"{node.module}.{a.name}" if f"{node.module}.{a.name}" in modules
                           else node.module for a in node.names]
            else:
                continue
            found |= {t for t in targets if t.split(".")[0] in LAYERS and t != name}
        graph[name] = {t if t in modules else t.rsplit(".", 1)[0] for t in found}
    return graph


def test_lower_layers_never_import_upper_ones():
    bad = [f"{m} imports {t}" for m, targets in module_imports().items() for t in targets
           if LAYERS.index(t.split(".")[0]) > LAYERS.index(m.split(".")[0])]
    assert not bad, bad


def test_no_import_cycles():
    graph = module_imports()
    state, cycles = {}, []

    def visit(m, path):
        state[m] = "open"
        for t in sorted(graph.get(m, ())):
            if state.get(t) == "open":
                cycles.append(path[path.index(t):] + [t])
            elif t not in state:
                visit(t, path + [t])
        state[m] = "done"

    for m in sorted(graph):
        if m not in state:
            visit(m, [m])
    assert not cycles, [" -> ".join(c) for c in cycles]


def test_the_graph_sees_function_level_imports():
    """The checks see imports inside functions too (analysis imports figures lazily)."""
    graph = module_imports()
    assert "experiments.figures" in graph["experiments.analysis"]
    assert "mjx_sim.devices" in graph["im.exploration"]
