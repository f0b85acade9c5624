"""The import structure: layers that only import down, and a runtime that never reaches torch.

Layers, bottom first (a module may import its own layer and the ones below, never one above):

0. ``cerl_deploy`` core: the modules at the package root (tree, checker, executor, condition
   model, bundle, runtime, decisions, profiling, trace, rerun logging, errors, extras, jsonio);
1. ``cerl_deploy.experts``: oracle noise and the VLM expert;
2. ``cerl_deploy.tasks``: the task folders, their registry, the episode harness;
3. ``cerl_deploy.cli``: the runtime's commands;
4. ``training``: torch, ``cerl-train``;
5. ``exporters``: checkpoint (training's) -> ONNX, ``cerl-export``.

Every import counts, also the ones inside functions. The one exception is a plug-in looked up by
name: ``cerl-bench --checkpoint`` asks :mod:`exporters.torch_eager` for its torch variants
(after checking that the ``[train]`` extra is installed); it is listed in ``PLUGINS``.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("cerl_deploy", "training", "exporters")
LAYERS = ("core", "experts", "tasks", "cli", "training", "exporters")
PLUGINS = {("cerl_deploy.cli.bench", "exporters.torch_eager")}
CORE_THIRD_PARTY = {"numpy", "onnxruntime", "py_trees", "click", "rerun"}  # rerun: only in rerun_log, lazily


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def layer(module: str) -> int:
    top, _, rest = module.partition(".")
    if top != "cerl_deploy":
        return LAYERS.index(top)
    sub = rest.partition(".")[0]
    return LAYERS.index(sub) if sub in ("experts", "tasks", "cli") else 0


def imports(path: Path) -> set[str]:
    """Every module ``path`` imports (at any depth), and every literal ``importlib.import_module``."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.add(node.module)
            found.update(f"{node.module}.{alias.name}" for alias in node.names)  # `from pkg import module`
        elif (isinstance(node, ast.Call) and getattr(node.func, "attr", None) == "import_module"
              and node.args and isinstance(node.args[0], ast.Constant)):
            found.add(node.args[0].value)
    return found


MODULES = {module_name(p): p for pkg in PACKAGES for p in sorted((ROOT / pkg).rglob("*.py"))}


def project_imports(module: str) -> set[str]:
    """The project modules ``module`` imports (names that are packages or modules of the project)."""
    return {name for name in imports(MODULES[module]) if name in MODULES}


def test_the_walk_sees_the_whole_project():
    assert {"cerl_deploy.runtime", "cerl_deploy.experts.vlm.client", "cerl_deploy.tasks.registry",
            "cerl_deploy.cli.run", "training.train", "exporters.cli"} <= set(MODULES)


@pytest.mark.parametrize("module", sorted(MODULES))
def test_imports_point_down_the_layers(module):
    upward = [(target, LAYERS[layer(target)]) for target in sorted(project_imports(module))
              if layer(target) > layer(module) and (module, target) not in PLUGINS]
    assert not upward, f"{module} ({LAYERS[layer(module)]}) imports a higher layer: {upward}"


def test_no_import_cycle_between_the_layers():
    edges = {(LAYERS[layer(m)], LAYERS[layer(t)]) for m in MODULES for t in project_imports(m)
             if (m, t) not in PLUGINS and layer(m) != layer(t)}
    assert all(LAYERS.index(a) > LAYERS.index(b) for a, b in edges), sorted(edges)


@pytest.mark.parametrize("module", sorted(m for m in MODULES if m.startswith("cerl_deploy")))
def test_the_runtime_never_imports_torch_training_or_exporters(module):
    bad = {name for name in imports(MODULES[module]) if name.split(".")[0] in ("torch", "training", "exporters")}
    bad -= {target for source, target in PLUGINS if source == module}
    assert not bad, f"{module} imports {sorted(bad)}"


@pytest.mark.parametrize("module", sorted(m for m in MODULES if m.startswith("cerl_deploy") and layer(m) == 0))
def test_the_core_needs_only_the_base_install(module):
    third_party = {name.split(".")[0] for name in imports(MODULES[module])} - set(sys.stdlib_module_names) - {"cerl_deploy"}
    assert third_party <= CORE_THIRD_PARTY, f"{module} imports {sorted(third_party - CORE_THIRD_PARTY)}"


def test_importing_every_runtime_module_loads_no_torch():
    """The same, as Python sees it: import every ``cerl_deploy`` module in a fresh interpreter."""
    names = sorted(m for m in MODULES if m.startswith("cerl_deploy"))
    script = (f"import importlib, sys\nfor name in {names!r}:\n    importlib.import_module(name)\n"
              "print(sorted(m for m in ('torch', 'training', 'exporters') if m in sys.modules))")
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "[]"
