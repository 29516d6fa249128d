"""Imports point only downward: every module of diffproj/, verify/ and reference/ imports
only modules of its own layer or of a lower one (the order of docs/architecture.md).

The imports are read from the source (ast), lazy ones inside functions included, so the
check needs no imports of its own and sees dependencies that only run on some paths.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

# Lowest first. A module belongs to the first entry that is it or a package above it;
# "diffproj" itself is the package's __init__, which re-exports the public names.
LAYERS: tuple[tuple[str, ...], ...] = (
    ("diffproj._xla", "diffproj.argtypes", "diffproj.io", "diffproj._linalg", "diffproj.tolerances",
     "diffproj.config_base", "diffproj.projection_config", "diffproj.config", "diffproj.jobs"),
    ("diffproj.scene", "diffproj.scene_json", "diffproj.obstacles", "diffproj.feasibility", "diffproj.behaviour",
     "diffproj.safety"),
    ("diffproj.basis",),
    ("diffproj.constraints", "diffproj.qp"),
    ("diffproj.projection", "diffproj.implicit", "diffproj.restarts", "diffproj.selection"),
    ("diffproj.planner",),
    ("diffproj.planners",),
    ("diffproj.sim",),
    ("diffproj.learn",),
    ("diffproj.bench",),
    ("diffproj.commands",),
    ("diffproj.cli", "diffproj.__main__", "diffproj"),
    ("verify",),
    ("reference",),
)
PACKAGES = ("diffproj", "verify", "reference")
# Inside the projection layer, lowest first: the package's own modules may import only the
# ones before them; "diffproj.projection" itself is the package's __init__ (the re-exports).
PROJECTION_LAYERS: tuple[tuple[str, ...], ...] = (
    ("diffproj.projection.ipm",),
    ("diffproj.projection.problem",),
    ("diffproj.projection.state",),
    ("diffproj.projection.iteration",),
    ("diffproj.projection.polish",),
    ("diffproj.projection.admm",),
    ("diffproj.projection.batch",),
    ("diffproj.projection",),
)


def layer_of(module: str, layers=LAYERS) -> int | None:
    """Index of the layer ``module`` belongs to (the longest matching entry), None for
    modules outside the checked packages (the standard library, third-party code)."""
    best, best_len = None, -1
    for index, names in enumerate(layers):
        for name in names:
            if (module == name or module.startswith(name + ".")) and len(name) > best_len:
                best, best_len = index, len(name)
    return best


def module_name(path: Path, root: Path = ROOT) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imported_modules(module: str, source: str, *, is_package: bool = False,
                     root: Path = ROOT) -> list[tuple[int, str]]:
    """(line, module) for every import in ``source``; relative imports are resolved against
    ``module``, and ``from P import name`` counts as P.name when that is a module file."""
    found = []
    package = module if is_package else module.rpartition(".")[0]
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found.extend((node.lineno, alias.name) for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            for alias in node.names:
                sub = f"{target}.{alias.name}"
                as_path = root.joinpath(*sub.split("."))
                if as_path.with_suffix(".py").exists() or (as_path / "__init__.py").exists():
                    found.append((node.lineno, sub))
                else:
                    found.append((node.lineno, target))
    return found


def upward_imports(module: str, source: str, *, is_package: bool = False, layers=LAYERS,
                   root: Path = ROOT) -> list[str]:
    """One message per import of ``module`` that points to a higher layer."""
    own = layer_of(module, layers)
    if own is None:
        return [f"{module} is in no layer: add it to LAYERS (tests/test_architecture.py) and docs/architecture.md"]
    bad = []
    for line, target in dict.fromkeys(imported_modules(module, source, is_package=is_package, root=root)):
        other = layer_of(target, layers)
        if other is not None and other > own:
            bad.append(f"{module}:{line} imports {target} (layer {other} > {own})")
    return bad


def _modules():
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            yield path


def test_no_module_imports_a_higher_layer():
    problems = []
    for path in _modules():
        name = module_name(path)
        problems += upward_imports(name, path.read_text(), is_package=path.name == "__init__.py")
    assert not problems, "\n".join(problems)


def test_every_module_is_in_a_layer():
    assert all(layer_of(module_name(p)) is not None for p in _modules())


def _projection_modules():
    return sorted((ROOT / "diffproj" / "projection").glob("*.py"))


def test_projection_modules_import_only_lower_ones():
    problems = []
    for path in _projection_modules():
        name = module_name(path)
        problems += upward_imports(name, path.read_text(), is_package=path.name == "__init__.py",
                                   layers=PROJECTION_LAYERS)
    assert not problems, "\n".join(problems)


def test_every_projection_module_is_in_a_projection_layer():
    names = {module_name(p) for p in _projection_modules()}
    listed = {name for names_ in PROJECTION_LAYERS for name in names_}
    assert names == listed


@pytest.mark.parametrize("module, source", [
    ("diffproj.projection.problem", "from .admm import ProjectionSolver\n"),
    ("diffproj.projection.polish", "def f():\n    from .batch import project_batch\n"),
    ("diffproj.projection.ipm", "from diffproj.projection.problem import Residuals\n"),
])
def test_the_checker_flags_an_upward_import_inside_the_projection(module, source):
    assert len(upward_imports(module, source, layers=PROJECTION_LAYERS)) == 1


@pytest.mark.parametrize("module, source", [
    ("diffproj.basis", "from diffproj.cli import main\n"),
    ("diffproj.planners.learned", "def f():\n    from ..learn.weights import load_weights\n"),
    ("diffproj.scene", "import reference.compare\n"),
    ("verify.kkt", "from reference import suite\n"),
    # the observation encoding is learn/'s: the learned planners get it with their network
    ("diffproj.planners.learned", "from ..learn.observation import to_observation\n"),
    ("diffproj.scene", "from .learn.observation import OBS_SIZE\n"),
])
def test_the_checker_flags_an_upward_import(module, source):
    assert len(upward_imports(module, source)) == 1


@pytest.mark.parametrize("module, source", [
    ("diffproj.planners.learned", "from ..scene import Scene\nfrom .base import ProjectionPlanner\n"),
    ("reference.compare", "from verify.kkt import projection_constraints\nimport numpy\n"),
    ("diffproj.bench.runner", "from ..learn.weights import load_planner_model\n"),
    ("diffproj.scene_json", "from .scene import Scene, make_scene\n"),
    ("verify.gradcheck", "from diffproj.learn.losses import residual_sum_loss\n"),
])
def test_the_checker_accepts_downward_imports(module, source):
    assert upward_imports(module, source) == []


def test_relative_imports_resolve_to_modules():
    found = imported_modules("diffproj.planners.learned", "from .. import qp\nfrom ..learn import weights\n")
    assert [m for _, m in found] == ["diffproj.qp", "diffproj.learn.weights"]
