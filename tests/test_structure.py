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


def test_xla_flags_are_set_by_entry_points_not_by_imports():
    import subprocess
    import sys

    from mjx_sim import xla_flags

    code = (
        "import os\n"
        "os.environ.pop('XLA_FLAGS', None)\n"
        "import mjx_sim, mjx_sim.rollout, experiments.sweep\n"
        "print('imported:', os.environ.get('XLA_FLAGS'))\n"
        "from experiments import dataset\n"
        "try:\n"
        "    dataset.main(['--help'])\n"
        "except SystemExit:\n"
        "    pass\n"
        "print('entry point:', os.environ.get('XLA_FLAGS'))\n")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                       env={k: v for k, v in os.environ.items() if k != "XLA_FLAGS"})
    assert r.returncode == 0, r.stderr
    seen = dict(line.split(": ", 1) for line in r.stdout.splitlines()
                if line.startswith(("imported: ", "entry point: ")))
    assert seen["imported"] == "None"  # importing sets nothing
    if xla_flags._jaxlib_version() < (0, 12) and not xla_flags._has_gpu_plugin():
        assert xla_flags.CPU_FUSION_FLAG in seen["entry point"]  # the entry point did
    if not (xla_flags._has_gpu_plugin() or xla_flags._has_gpu_device()):
        assert f"{xla_flags.OPT_LEVEL_FLAG}=1" in seen["entry point"]


def test_a_level_in_xla_flags_is_kept(monkeypatch):
    """A user's --xla_backend_optimization_level stays; without one the CPU default joins the
    flags already there, once."""
    from mjx_sim import xla_flags

    monkeypatch.setattr(xla_flags, "_has_gpu_plugin", lambda: False)
    monkeypatch.setattr(xla_flags, "_has_gpu_device", lambda: False)
    monkeypatch.setenv("XLA_FLAGS", "--xla_backend_optimization_level=3 --foo")
    xla_flags.set_cpu_flags()
    assert "--xla_backend_optimization_level=3" in os.environ["XLA_FLAGS"]
    assert "optimization_level=1" not in os.environ["XLA_FLAGS"]
    monkeypatch.setenv("XLA_FLAGS", "--foo")
    xla_flags.set_cpu_flags()
    xla_flags.set_cpu_flags()
    assert os.environ["XLA_FLAGS"].count("--xla_backend_optimization_level=1") == 1
    assert os.environ["XLA_FLAGS"].startswith("--foo")
    monkeypatch.setattr(xla_flags, "_has_gpu_device", lambda: True)
    monkeypatch.setenv("XLA_FLAGS", "--foo")
    xla_flags.set_cpu_flags()
    assert "optimization_level" not in os.environ["XLA_FLAGS"]
    monkeypatch.setattr(xla_flags, "_has_gpu_plugin", lambda: True)
    monkeypatch.setenv("XLA_FLAGS", "--foo")
    xla_flags.set_cpu_flags()
    assert os.environ["XLA_FLAGS"] == "--foo"


def test_a_modules_main_guard_is_its_last_statement():
    """`python -m pkg.mod` runs main() where the guard stands: anything defined after it does
    not exist yet then (a NameError that importing the module would never show)."""
    late = []
    for package in LAYERS:
        for dirpath, _, files in os.walk(os.path.join(ROOT, package)):
            for fn in files:
                if not fn.endswith(".py"):
                    continue
                path = os.path.join(dirpath, fn)
                with open(path) as f:
                    body = ast.parse(f.read(), path).body
                guards = [i for i, node in enumerate(body) if isinstance(node, ast.If)
                          and "__name__" in ast.unparse(node.test)]
                if guards and guards[-1] != len(body) - 1:
                    late.append(os.path.relpath(path, ROOT))
    assert not late, late
