"""The house rules, read from the source with ``ast``: imports point down the layers, never in a cycle.

Layers (README "What is where"): 0 errors, version, configs, config_domains, overrides, outputs, text, store;
1 rotations, dynamics, features; 2 data, sim; 3 models; 4 training; 5 evaluation, rollout, runs, fitted, mpc,
stage_results; 6 study, study_stages, stage_runner, report, plots, sweeps; 7 commands, cli. A module may
import its own layer or lower ones. Function-local imports are only for heavy
optional dependencies (orbax, matplotlib).
"""

import ast
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1] / "helijax"
LAYERS = {
    "errors": 0, "version": 0, "configs": 0, "config_domains": 0, "outputs": 0, "text": 0, "overrides": 0, "store": 0,
    "rotations": 1, "dynamics": 1, "features": 1,
    "data": 2, "sim": 2,
    "models": 3,
    "training": 4,
    "evaluation": 5, "rollout": 5, "runs": 5, "fitted": 5, "mpc": 5, "stage_results": 5,
    "study": 6, "report": 6, "plots": 6, "sweeps": 6, "study_stages": 6, "stage_runner": 6,
    "commands": 7, "cli": 7,
}
LOCAL_IMPORTS_ALLOWED = ("orbax", "matplotlib")


def module_name(path: pathlib.Path) -> str:
    rel = path.relative_to(ROOT.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


MODULES = {module_name(p): p for p in sorted(ROOT.rglob("*.py"))}


def resolve(name: str) -> str | None:
    """The helijax module an import refers to (the longest known prefix), or None for third-party code."""
    if not (name == "helijax" or name.startswith("helijax.")):
        return None
    parts = name.split(".")
    for n in range(len(parts), 0, -1):
        candidate = ".".join(parts[:n])
        if candidate in MODULES:
            return candidate
    return None


def imports(path: pathlib.Path):
    """``(target module or None, raw name, line, is function-local)`` of every import in a file."""
    tree = ast.parse(path.read_text())
    local_nodes = {id(n) for f in ast.walk(tree) if isinstance(f, (ast.FunctionDef, ast.AsyncFunctionDef))
                   for n in ast.walk(f) if isinstance(n, (ast.Import, ast.ImportFrom))}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [f"{node.module}.{a.name}" for a in node.names] if node.module.startswith("helijax") else [
                node.module]
        else:
            continue
        for raw in names:
            yield resolve(raw), raw, node.lineno, id(node) in local_nodes


def layer(module: str) -> int:
    top = module.split(".")[1] if module != "helijax" else None
    if top is None:
        return 8  # the package root: the public API (may re-export anything)
    assert top in LAYERS, f"{module}: not in the layer table; add it to README's 'What is where' and LAYERS"
    return LAYERS[top]


def test_every_module_has_a_layer():
    for name in MODULES:
        layer(name)


@pytest.mark.parametrize("name", sorted(MODULES))
def test_imports_point_down(name):
    for target, raw, line, _ in imports(MODULES[name]):
        if target is None or target == name:
            continue
        assert layer(target) <= layer(name), f"{name}:{line} imports {raw} (layer {layer(target)} > {layer(name)})"


def test_argparse_lives_only_in_the_command_line():
    users = sorted(name for name, path in MODULES.items()
                   if any(raw.split(".")[0] == "argparse" for _, raw, _, _ in imports(path)))
    assert users and all(n == "helijax.cli" or n.startswith("helijax.commands") for n in users), users


@pytest.mark.parametrize("name", sorted(MODULES))
def test_function_local_imports_only_defer_heavy_optional_dependencies(name):
    for target, raw, line, local in imports(MODULES[name]):
        if local:
            assert target is None and raw.split(".")[0] in LOCAL_IMPORTS_ALLOWED, (
                f"{name}:{line}: function-local import of {raw}; import it at the top of the module")


def test_no_import_cycles():
    graph = {n: {t for t, _, _, _ in imports(p) if t is not None and t != n} for n, p in MODULES.items()}
    state, stack = {}, []

    def visit(n):
        state[n] = "open"
        stack.append(n)
        for m in sorted(graph[n]):
            if state.get(m) == "open":
                cycle = stack[stack.index(m):] + [m]
                raise AssertionError("import cycle: " + " -> ".join(cycle))
            if m not in state:
                visit(m)
        stack.pop()
        state[n] = "done"

    for n in sorted(graph):
        if n not in state:
            visit(n)


def test_the_checker_sees_an_upward_import(tmp_path):
    """The rule can fail: a layer-1 module importing the study is caught."""
    bad = tmp_path / "features.py"
    bad.write_text("from helijax import study\n\ndef f():\n    import helijax.training\n")
    found = list(imports(bad))
    assert ("helijax.study", "helijax.study", 1, False) in found
    assert any(local and raw == "helijax.training" for _, raw, _, local in found)
    assert layer("helijax.study") > layer("helijax.features")
