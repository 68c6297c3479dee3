"""The packages' import graph: no circle, and imports only go one way.

The layers, from the top: the commands (`experiments/*.py`, and the measurements in
`experiments/diagnostics/`, commands too), what they share (`experiments/runner/`), the
algorithm (`skewfit_jax`), the environments (`envs_mjx`). A module imports from its own layer
or a lower one, never from a higher one (runner/ may use a diagnostics module), and no import
closes a circle. Imports are read from the source with `ast`, at any depth
(an import inside a function counts as much as one at the top of the file), so the test runs
in a fraction of a second and imports nothing.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("experiments", "skewfit_jax", "envs_mjx")


def module_files(root: Path = ROOT) -> dict[str, Path]:
    """Every module of PACKAGES by dotted name (a package by its `__init__.py`)."""
    modules = {}
    for package in PACKAGES:
        for path in sorted((root / package).rglob("*.py")):
            parts = list(path.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            modules[".".join(parts)] = path
    return modules


def _known(name: str, modules) -> str | None:
    """`name` itself if it is one of our modules, else its longest prefix that is, else None."""
    parts = name.split(".")
    for end in range(len(parts), 0, -1):
        candidate = ".".join(parts[:end])
        if candidate in modules:
            return candidate
    return None


def imports_of(module: str, path: Path, modules) -> set[str]:
    """The modules of ours that `module` imports anywhere in its file."""
    is_package = path.name == "__init__.py"
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: resolved against this module's package
                package = module.split(".")
                if not is_package:
                    package = package[:-1]
                package = package[: len(package) - (node.level - 1)]
                base = ".".join(package + ([base] if base else []))
            # `from a.b import c`: c may be a module of its own, else a name in a.b.
            names = [f"{base}.{alias.name}" if f"{base}.{alias.name}" in modules else base for alias in node.names]
        else:
            continue
        for name in names:
            target = _known(name, modules)
            if target is not None and target != module:
                found.add(target)
    return found


def import_graph(root: Path = ROOT) -> dict[str, set[str]]:
    modules = module_files(root)
    return {module: imports_of(module, path, modules) for module, path in modules.items()}


def circles(graph: dict[str, set[str]]) -> list[tuple[list[str], list[str]]]:
    """Per strongly connected component of more than one module: (a circle through it, as a chain
    of modules ending where it starts, and all the component's modules)."""
    index, low, on_stack, stack, components = {}, {}, set(), [], []

    def visit(node):  # Tarjan's algorithm; the graph is a few hundred modules, recursion is fine
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for successor in sorted(graph[node]):
            if successor not in index:
                visit(successor)
                low[node] = min(low[node], low[successor])
            elif successor in on_stack:
                low[node] = min(low[node], index[successor])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                components.append(set(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)

    found = []
    for component in components:
        start = min(component)
        # Breadth-first within the component from `start` back to it: the shortest circle through it.
        parents, frontier, last = {start: None}, [start], None
        while last is None:
            following = []
            for node in frontier:
                successors = graph[node] & component
                if start in successors:
                    last = node
                    break
                for successor in sorted(successors - parents.keys()):
                    parents[successor] = node
                    following.append(successor)
            frontier = following
        chain = [last]
        while parents[chain[-1]] is not None:
            chain.append(parents[chain[-1]])
        chain = chain[::-1] + [start]
        found.append((chain, sorted(component)))
    return found


def _layer(module: str) -> str:
    parts = module.split(".")
    if parts[0] != "experiments":
        return parts[0]
    if len(parts) == 1:
        return "experiments"  # the package's __init__
    if parts[1] == "runner":
        return "runner"
    # experiments.diagnostics.* are commands too (`python -m experiments.diagnostics.NAME`): they may
    # import the other commands, and runner/ may import them.
    return "diagnostics" if parts[1] == "diagnostics" else "command"


# Which layers each layer must not import.
FORBIDDEN = {
    "runner": {"command"},
    "skewfit_jax": {"experiments", "command", "diagnostics", "runner"},
    "envs_mjx": {"experiments", "command", "diagnostics", "runner", "skewfit_jax"},
}
WHY = {
    "runner": "experiments/runner/ imports a command module",
    "skewfit_jax": "skewfit_jax imports experiments",
    "envs_mjx": "envs_mjx imports {target}",
}


def layer_violations(graph: dict[str, set[str]]) -> list[str]:
    found = []
    for module in sorted(graph):
        for target in sorted(graph[module]):
            if _layer(target) in FORBIDDEN.get(_layer(module), ()):
                why = WHY[_layer(module)].format(target=target.split(".")[0])
                found.append(f"{module} -> {target} ({why})")
    return found


def test_the_graph_is_read():
    graph = import_graph()
    assert "skewfit_jax.checkpoint" in graph["experiments.runner.host_loop"]  # `from skewfit_jax import checkpoint`
    assert "skewfit_jax.sac" in graph["experiments.runner.presets"]  # inside a function


def test_no_import_circle():
    found = circles(import_graph())
    message = "\n".join(
        f"import circle: {' -> '.join(chain)}\n  (all {len(members)} modules in it: {', '.join(members)})"
        for chain, members in found
    )
    assert not found, message


def test_imports_go_one_way():
    found = layer_violations(import_graph())
    assert not found, "imports against the layers (commands -> runner -> skewfit_jax -> envs_mjx):\n" + "\n".join(found)


def test_the_checks_find_a_planted_circle(tmp_path):
    for package in PACKAGES:
        (tmp_path / package).mkdir()
        (tmp_path / package / "__init__.py").write_text("")
    (tmp_path / "experiments" / "runner").mkdir()
    (tmp_path / "experiments" / "runner" / "__init__.py").write_text("")
    (tmp_path / "experiments" / "runner" / "a.py").write_text("def f():\n    from experiments import cmd\n")
    (tmp_path / "experiments" / "cmd.py").write_text("import experiments.runner.a\n")
    (tmp_path / "envs_mjx" / "env.py").write_text("from . import other\nfrom skewfit_jax import algo\n")
    (tmp_path / "envs_mjx" / "other.py").write_text("from .env import x\n")
    (tmp_path / "skewfit_jax" / "algo.py").write_text("")
    graph = import_graph(tmp_path)
    chains = sorted(chain for chain, _ in circles(graph))
    assert chains == [
        ["envs_mjx.env", "envs_mjx.other", "envs_mjx.env"],
        ["experiments.cmd", "experiments.runner.a", "experiments.cmd"],
    ]
    assert layer_violations(graph) == [
        "envs_mjx.env -> skewfit_jax.algo (envs_mjx imports skewfit_jax)",
        "experiments.runner.a -> experiments.cmd (experiments/runner/ imports a command module)",
    ]
