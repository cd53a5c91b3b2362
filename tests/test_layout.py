"""The package's layout (issue 25): imports run down the layers, modules stay small, old paths still work."""
import ast
import importlib
import sys
import warnings
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "torchstack"
LAYERS = {"config": 0, "game": 1, "learn": 2, "drive": 3}
"""The layers, bottom first; the shell (top-level modules) is above them all."""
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
    """game <- learn <- drive <- shell, config below all: no module imports from a layer above its own."""
    upward = []
    for path in _modules():
        here = _layer(_module_name(path))
        for line, target in _imports(path):
            if _layer(target) > here:
                upward.append(f"{path.relative_to(PACKAGE.parent)}:{line} imports {target}")
    assert not upward, "\n".join(upward)
    # the check itself sees an upward import: drive/env.py imports the FSE from game/, not the reverse
    env = PACKAGE / "drive" / "env.py"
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


def test_no_module_is_over_350_lines():
    long = [f"{p.relative_to(PACKAGE.parent)}: {n}" for p in _modules()
            if (n := len(p.read_text().splitlines())) > 350]
    assert not long, long


OLD = {
    "torchstack.scenario": ["build_tables", "Tables", "state_index", "state_of", "cost_terms", "COEFFICIENTS",
                            "coefficient_jacobian", "utility_from_coefficients", "action_name"],
    "torchstack.game": ["FSE", "fse_dp", "solve_leader", "LeaderSolverOptions", "composite", "driver_best_response",
                        "quantal_response", "driver_value", "follower_stage", "apply_arrival", "refine_candidates"],
    "torchstack.solver": ["solve_leader", "LeaderSolverOptions", "stackelberg_lp_optima", "refine_candidates",
                          "_grid_points", "_grid_values", "_best_grid_points", "_basin_candidates", "_grid_neighbours"],
    "torchstack.distributed": ["LOCAL", "from_environment", "shutdown", "root_cause"],
    "torchstack.models": ["driver_model", "model_of", "model_class", "params_to", "ResidualModel"],
    "torchstack.features": ["FeatureModel", "true_coefficients", "effective_coefficients"],
    "torchstack.meta": ["meta_iteration", "predictive_loss", "tree_map", "replace_row_means"],
    "torchstack.adaptation": ["adapt_parameters", "adapt_utility"],
    "torchstack.data": ["generate_dataset", "Records", "TreeIndex"],
    "torchstack.planning": ["make_plan", "run_episode", "start_of", "forced_deviations", "SCHEMES", "Episode"],
    "torchstack.online": ["OnlineAssistant", "OnlineEpisode", "row_continuations", "adapt_online", "fisher",
                          "candidates", "choose", "information_gain", "unsafe_outcomes", "plan_of"],
    "torchstack.env": ["ENV_ID", "AssistiveDrivingEnv", "AssistiveDrivingVectorEnv", "StackelbergAssistant",
                       "keep_policy", "response_table", "start_states", "render_frame", "render_text",
                       "adaptation_rows"],
    "torchstack.config": ["Config", "ConfigError", "ScenarioConfig", "TrainConfig", "AdaptConfig", "PlanConfig",
                          "OnlineConfig", "SolverConfig", "load_config", "config_from_json_dict", "ACTIONS", "KEEP",
                          "STOP", "SECTIONS", "MODELS", "load_utility_file"],
}
"""Old module paths and names that code outside the package imported from them before issue 25."""


@pytest.mark.parametrize("old", sorted(OLD))
def test_old_module_paths_still_import(old):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        module = importlib.import_module(old)
    missing = [n for n in OLD[old] if not hasattr(module, n)]
    assert not missing, f"{old} lacks {missing}"


def test_an_old_path_is_its_new_module_and_warns():
    sys.modules.pop("torchstack.scenario", None)
    with pytest.warns(DeprecationWarning, match="torchstack.game.scenario"):
        old = importlib.import_module("torchstack.scenario")
    from torchstack.game import scenario as new
    assert old is new


def test_the_env_registers_from_the_old_path_and_keeps_from_checkpoint():
    import gymnasium
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        import torchstack.env as old
    from torchstack.drive.assistant import StackelbergAssistant
    assert "torchstack/AssistiveDriving-v0" in gymnasium.registry
    assert issubclass(old.StackelbergAssistant, StackelbergAssistant)
    assert callable(old.StackelbergAssistant.from_checkpoint)
    env = gymnasium.make("torchstack/AssistiveDriving-v0", driver_type=1)
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)
