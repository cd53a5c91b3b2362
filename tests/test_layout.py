"""The package's layout: imports run down the layers, no module imports another's private names, no old
module path, each subpackage says what it offers."""
import ast
import importlib
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "torchstack"
LAYERS = {"config": 0, "game": 1, "learn": 2, "drive": 3, "worlds": 3}
"""The layers, bottom first (a drive takes place in a world: ``drive/`` and ``worlds/`` are one layer); the shell
(top-level modules and ``evaluation/``) is above them all."""
SHELL = 4


def _layer(module: str) -> int:
    parts = module.split(".")
    return LAYERS.get(parts[1], SHELL) if len(parts) > 1 else SHELL


def _module_name(path: Path) -> str:
    rel = path.relative_to(PACKAGE.parent).with_suffix("")
    parts = list(rel.parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path):
    """Every torchstack module ``path`` imports (at module level or inside functions), resolved."""
    name = _module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[:len(package.split(".")) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if target.startswith("torchstack"):
                yield node.lineno, target
        elif isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.startswith("torchstack"):
                    yield node.lineno, alias.name


def _modules():
    return sorted(p for p in PACKAGE.rglob("*.py") if "__pycache__" not in p.parts)


def test_imports_run_down_the_layers_only():
    """game <- learn <- drive and worlds <- shell, config below all: no module imports from a layer above its own."""
    upward = []
    for path in _modules():
        here = _layer(_module_name(path))
        for line, target in _imports(path):
            if _layer(target) > here:
                upward.append(f"{path.relative_to(PACKAGE.parent)}:{line} imports {target}")
    assert not upward, "\n".join(upward)
    # the check itself sees a downward import: drive/envs/responses.py imports the FSE from game/
    env = PACKAGE / "drive" / "envs" / "responses.py"
    assert any(_layer(t) == LAYERS["game"] for _, t in _imports(env))


def test_config_imports_nothing_else_of_the_package():
    for path in (PACKAGE / "config").glob("*.py"):
        assert all(t.startswith("torchstack.config") for _, t in _imports(path)), path


def test_no_circular_import_at_module_level():
    graph = {}
    for path in _modules():
        tree = ast.parse(path.read_text())
        top = [n for n in tree.body if isinstance(n, (ast.Import, ast.ImportFrom))]
        name = _module_name(path)
        graph[name] = set()
        for line, target in _imports(path):
            if any(n.lineno == line for n in top):
                graph[name].add(target)
    state = {}

    def visit(m, trail):
        if state.get(m) == "done" or m not in graph:
            return
        assert state.get(m) != "open", "circular import: " + " -> ".join(trail + [m])
        state[m] = "open"
        for t in graph[m]:
            if t != m and not m.startswith(t + "."):  # a package's own __init__ is not a cycle
                visit(t, trail + [m])
        state[m] = "done"
    for m in graph:
        visit(m, [])


def test_no_module_imports_a_private_name_of_another():
    """A module uses another's public names only (a private helper that two modules need is public)."""
    found = []
    for path in _modules():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and (node.level or (node.module or "").startswith("torchstack")):
                private = [a.name for a in node.names if a.name.startswith("_") and not a.name.startswith("__")]
                if private:
                    found.append(f"{path.relative_to(PACKAGE.parent)}:{node.lineno} imports {private}")
    assert not found, "\n".join(found)


@pytest.mark.parametrize("old", ["torchstack.scenario", "torchstack.solver", "torchstack.distributed",
                                 "torchstack.models", "torchstack.features", "torchstack.meta", "torchstack.adaptation",
                                 "torchstack.data", "torchstack.planning", "torchstack.online", "torchstack.env",
                                 "torchstack.pilot", "torchstack.drive.env", "torchstack.drive.highway_drive",
                                 "torchstack.drive.traffic", "torchstack.drive.meta_drives"])
def test_no_old_module_path(old):
    """The module paths before the layout by concept are gone (no release was ever made with them)."""
    with pytest.raises(ModuleNotFoundError):
        importlib.import_module(old)


@pytest.mark.parametrize("package", ["torchstack.game", "torchstack.learn", "torchstack.drive.planning",
                                     "torchstack.drive.online", "torchstack.drive.envs", "torchstack.drive.pilot",
                                     "torchstack.worlds", "torchstack.evaluation"])
def test_each_subpackage_exports_its_public_names(package):
    module = importlib.import_module(package)
    names = getattr(module, "__all__", None)
    assert names, f"{package} lists no public names"
    missing = [n for n in names if not hasattr(module, n)]
    assert not missing, f"{package}.__all__ names {missing}, which it lacks"


def test_the_envs_register_on_importing_their_package():
    import gymnasium
    sys.modules.pop("torchstack.drive.envs", None)
    importlib.import_module("torchstack.drive.envs")
    assert "torchstack/AssistiveDriving-v0" in gymnasium.registry and "torchstack/Highway-v0" in gymnasium.registry
    env = gymnasium.make("torchstack/AssistiveDriving-v0", driver_type=1)
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)


def test_no_branch_on_the_world_or_the_models_kind_outside_their_packages():
    """Planning, online learning, the window, evaluation and the scripts ask a world what it offers (its
    interface) and never which world it is; only learn/ knows which driver model it is."""
    import re
    root = PACKAGE.parent
    world = re.compile(r"""sim\s*[!=]=\s*["']|\.name\s*[!=]=\s*["'](grid|highway)"""
                       r"""|isinstance\([^)]*(GridWorld|HighwayWorld)""")
    kind = re.compile(r"""kind\s*[!=]=\s*["'](tabular|features|residual)""")
    found = []
    for path in [*_modules(), *(root / s for s in ("train.py", "adapt.py", "evaluate.py", "drive.py"))]:
        rel = path.relative_to(root).as_posix()
        for i, line in enumerate(path.read_text().splitlines(), 1):
            if world.search(line) and not rel.startswith("torchstack/worlds/"):
                found.append(f"{rel}:{i}: {line.strip()}")
            if kind.search(line) and not rel.startswith("torchstack/learn/"):
                found.append(f"{rel}:{i}: {line.strip()}")
    assert not found, "\n".join(found)


def test_every_file_the_docs_name_exists():
    """Each path of the package, its tests, experiments or benchmarks that README.md or docs/ names is a file (or a
    folder) of this checkout: the docs follow a module that moves. (Python's cache folders aside, and a path under a
    heading that says it is not built yet.)"""
    import re
    root = PACKAGE.parent
    missing = []
    for doc in [root / "README.md", *sorted((root / "docs").glob("*.md"))]:
        heading = ""
        for n, line in enumerate(doc.read_text().splitlines(), 1):
            heading = line if line.startswith("#") else heading
            for path in re.findall(r"\b(?:torchstack|tests|experiments|benchmarks)/[A-Za-z0-9_/]*[A-Za-z0-9_]\.py\b|"
                                   r"\btorchstack/[A-Za-z0-9_/]+/", line):
                if "__pycache__" in path or "not built" in heading.lower():
                    continue
                if not (root / path).exists():
                    missing.append(f"{doc.relative_to(root)}:{n}: {path}")
    assert not missing, "\n".join(missing)
