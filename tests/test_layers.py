r"""The project's imports point one way, in layers, with no cycle (README, "Layout").

Every project ``.py`` file is parsed with ``ast``; every import in it counts, at module level
and inside functions alike. The layers, lowest first:

1. the paper modules (``distributions``, ``networks``, ``rssm``, ``r2_loss``, ``world_model``,
   ``behavior``, ``optim``, ``replay``, ``agent``);
2. what plugs into the agent from outside: ``baselines/`` and the speed forms ``fast/``;
3. the env side: ``suites/`` (the benchmark suites, the vector env, the rendering backends) ←
   ``envs.py``;
4. the run plumbing, ``infra/``: given its agent and env factories by its caller, it imports
   neither ``envs`` nor a suite (so the env side and the run plumbing never import each other);
5. ``train.py``, the file that joins the layers, with ``config.py``, the hyperparameter sheet;
6. ``tools/``;
7. ``tests/``.

A file may import its own layer and the layers below it (the run plumbing not the env side);
and no chain of imports may lead from a file back to itself.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PAPER = ("distributions", "networks", "rssm", "r2_loss", "world_model", "behavior", "optim", "replay", "agent")
NAMES = {1: "the paper modules", 2: "baselines/ and fast/", 3: "the env side (suites/, envs.py)",
         4: "the run plumbing (infra/)", 5: "train.py and config.py", 6: "tools/", 7: "tests/"}
FOLDERS = {"baselines": 2, "fast": 2, "suites": 3, "infra": 4, "tools": 6, "tests": 7}
FILES = {**{name: 1 for name in PAPER}, "envs": 3, "train": 5, "config": 5}
# The layers each layer may import: its own and those below, except that the run plumbing is given
# its envs by its caller (train.py) instead of importing the env side.
MAY_IMPORT = {1: {1}, 2: {1, 2}, 3: {1, 2, 3}, 4: {1, 2, 4}, 5: {1, 2, 3, 4, 5}, 6: {1, 2, 3, 4, 5, 6},
              7: {1, 2, 3, 4, 5, 6, 7}}


def project_modules(root: Path) -> dict[str, Path]:
    """Dotted module name → file, for every ``.py`` file of the project (hidden folders left out)."""
    modules = {}
    for path in sorted(root.rglob("*.py")):
        parts = path.relative_to(root).with_suffix("").parts
        if any(part.startswith(".") for part in parts):
            continue
        if parts[-1] == "__init__":
            parts = parts[:-1]
        modules[".".join(parts)] = path
    return modules


def layer_of(module: str) -> int | None:
    """The layer of a project module (None: a file no layer names)."""
    top = module.split(".")[0]
    if "." in module or module in FOLDERS:
        return FOLDERS.get(top)
    return FILES.get(top)


def imports_of(module: str, path: Path, modules: dict) -> list[tuple[int, str]]:
    """(line, imported project module) for every import in the file, function-local ones too.

    ``import a.b`` names ``a.b``; ``from a import b`` names the module ``a.b`` when there is one,
    else ``a``; relative imports are resolved against the file's package; a test's bare
    ``import _suites`` names its sibling ``tests._suites``.
    """
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found = []

    def resolve(name: str) -> str | None:
        for candidate in (name, f"{package}.{name}" if package == "tests" else None):
            if candidate is None:
                continue
            while candidate and candidate not in modules:  # a name inside a module: the module
                candidate = candidate.rpartition(".")[0]
            if candidate:
                return candidate
        return None

    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join([*anchor, base] if base else anchor)
            targets = [f"{base}.{alias.name}" if f"{base}.{alias.name}" in modules else base for alias in node.names]
        else:
            continue
        for target in targets:
            resolved = resolve(target)
            if resolved is not None and resolved != module:
                found.append((node.lineno, resolved))
    return found


def import_graph(root: Path) -> tuple[dict, dict]:
    """(modules, edges): module → file, and module → [(line, imported module), ...]."""
    modules = project_modules(root)
    return modules, {module: imports_of(module, path, modules) for module, path in modules.items()}


def upward_imports(root: Path) -> list[str]:
    """One line for each import of a layer that its importer may not import."""
    modules, edges = import_graph(root)
    problems = []
    for module, imported in edges.items():
        layer = layer_of(module)
        for line, target in imported:
            target_layer = layer_of(target)
            if layer is not None and target_layer is not None and target_layer not in MAY_IMPORT[layer]:
                problems.append(f"{modules[module].relative_to(root)}:{line} ({NAMES[layer]}) imports {target} "
                                f"({NAMES[target_layer]})")
    return problems


def import_cycles(root: Path) -> list[str]:
    """Each import cycle as its chain of files, ``a.py:3 → b.py:7 → a.py`` (one per cycle found)."""
    modules, edges = import_graph(root)
    state, stack, cycles, seen = {}, [], [], set()

    def visit(module):
        state[module] = "open"
        stack.append(module)
        for line, target in edges[module]:
            if state.get(target) == "open":
                chain = stack[stack.index(target):]
                key = frozenset(chain)
                if key not in seen:
                    seen.add(key)
                    lines = {m: next(n for n, t in edges[m] if t == nxt) for m, nxt in zip(chain, chain[1:] + [target])}
                    cycles.append(" → ".join(f"{modules[m].relative_to(root)}:{lines[m]}" for m in chain)
                                  + f" → {modules[target].relative_to(root)}")
            elif target not in state:
                visit(target)
        stack.pop()
        state[module] = "done"

    for module in sorted(edges):
        if module not in state:
            visit(module)
    return cycles


# ------------------------------------------------------------------------------ the project
def test_every_project_file_has_a_layer():
    modules = project_modules(ROOT)
    unplaced = sorted(str(path.relative_to(ROOT)) for module, path in modules.items() if layer_of(module) is None)
    assert not unplaced, f"files no layer names (add them to tests/test_layers.py): {unplaced}"
    assert {"agent", "envs", "train", "config", "suites.vector_env", "suites.rendering", "infra.run"} <= set(modules)


def test_no_file_imports_a_layer_above_it():
    problems = upward_imports(ROOT)
    assert not problems, "imports against the layers:\n" + "\n".join(problems)


def test_no_import_cycle():
    cycles = import_cycles(ROOT)
    assert not cycles, "import cycles:\n" + "\n".join(cycles)


# ------------------------------------------------------------------------------ the checker itself
def write(root: Path, files: dict) -> Path:
    for name, text in files.items():
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        (root / name).write_text(text)
    return root


def test_the_checker_finds_a_function_local_upward_import_and_names_its_line(tmp_path):
    root = write(tmp_path, {"replay.py": "import numpy\n\n\ndef f():\n    import train\n",
                            "train.py": "import replay\n", "infra/__init__.py": "",
                            "infra/run.py": "def start():\n    from envs import make_env\n",
                            "envs.py": "from suites import dmc\n", "suites/__init__.py": "",
                            "suites/dmc.py": "from infra import run\n"})
    assert sorted(upward_imports(root)) == [
        "infra/run.py:2 (the run plumbing (infra/)) imports envs (the env side (suites/, envs.py))",
        "replay.py:5 (the paper modules) imports train (train.py and config.py)",
        "suites/dmc.py:1 (the env side (suites/, envs.py)) imports infra.run (the run plumbing (infra/))"]


def test_the_checker_reports_a_cycle_as_its_chain(tmp_path):
    root = write(tmp_path, {"envs.py": "from suites.vector_env import VectorEnv\n", "suites/__init__.py": "",
                            "suites/vector_env.py": "def worker():\n    import envs\n",
                            "suites/dmc.py": "from . import vector_env\n", "train.py": "import envs\n"})
    assert import_cycles(root) == ["envs.py:1 → suites/vector_env.py:2 → envs.py"]
    assert imports_of("suites.dmc", root / "suites/dmc.py", project_modules(root)) == [(1, "suites.vector_env")]


@pytest.mark.parametrize("source, expected", [
    ("from suites import rendering, FLAGS\n", ["suites.rendering", "suites"]),
    ("import suites.dmc as dmc\n", ["suites.dmc"]),
    ("from suites.dmc import DMCEnv\n", ["suites.dmc"]),
    ("import numpy, torch\n", []),
])
def test_the_checker_resolves_names_to_files(tmp_path, source, expected):
    root = write(tmp_path, {"suites/__init__.py": "", "suites/rendering.py": "", "suites/dmc.py": "",
                            "train.py": source})
    assert [target for _, target in imports_of("train", root / "train.py", project_modules(root))] == expected
