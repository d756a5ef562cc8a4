"""The import contract of the package, checked on the source (docs/architecture.md).

* A module's layer comes from its path: the root modules (conventions, errors, status, version),
  then ``mechanics/``, ``io/``, ``optimize/``, ``forward/``, ``scenario/``, ``study/``,
  ``plot.py``, ``cli.py`` (with the command's entry point ``__main__.py``) and, on top,
  the public facade ``spinestab/__init__.py``. Every module belongs to a layer.
* A module imports only from its own layer or below. Every form of import is resolved to
  the module it loads: ``import spinestab.a.b``, ``from spinestab.a import b`` (module or
  name), ``from spinestab import X`` (a subpackage, or a name of the facade), relative
  imports, imports inside functions or under ``TYPE_CHECKING``, and
  ``importlib.import_module("spinestab...")`` with a literal name.
* Private names (``_x``) never cross packages, neither imported nor read as attributes of
  an imported module.
* matplotlib only in ``plot``, argparse only in ``cli``, numba only in ``forward/kernels``
  and ``forward/chain_kernels``,
  opensim (optional) only in ``io/osim_import``; mujoco (optional) only in
  ``io/myotorso``; dask, distributed, xarray, zarr and SALib only in ``study/``.
* No import cycles, type-only ones included.

The checker takes the package folder, so the suite plants each kind of violation in a
copy of the package and sees it reported.
"""

from __future__ import annotations

import ast
import shutil
from dataclasses import dataclass
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "src" / "spinestab"

#: Layers from the bottom up: a module may import from its own layer and the ones below.
LAYERS = (
    (
        "root",
        (
            "allocator",
            "blas",
            "compile_child",
            "conventions",
            "errors",
            "forked",
            "kernel_cache",
            "progress",
            "status",
            "version",
        ),
    ),
    ("mechanics", ("mechanics",)),
    ("io", ("io",)),
    ("optimize", ("optimize",)),
    ("forward", ("forward",)),
    ("analysis", ("analysis",)),
    ("scenario", ("scenario",)),
    ("study", ("study",)),
    ("plot", ("plot",)),
    ("cli", ("cli", "__main__")),  # the command and its entry point
    ("facade", ("",)),
)
#: Third-party packages only the named modules may import.
EXCLUSIVE = {
    "matplotlib": ("plot",),
    "argparse": ("cli",),
    "threadpoolctl": ("blas",),
    # Two kernels: the single joint's (its batch and sweep layout) and the lumbar chain's
    # (15 DOF, polyline fascicles), each the twin of its own numpy reference; numba stays
    # optional for both callers, which import them under try/except ImportError. The
    # chain's static optimisation has two more, each the twin of its numpy reference and
    # imported the same way: its per-frame geometry, muscle state and equations (numpy
    # spends its time there on (frames, fascicles, 15) temporaries) and its per-frame QP
    # (a frame's 15 x 218 matrix stays in cache for all of its Newton iterations).
    "numba": (
        "forward.kernels",
        "forward.chain_kernels",
        "mechanics.chain_problem_kernels",
        "optimize.chain_qp_kernels",
    ),
    "opensim": ("io.osim_import",),  # optional: the moment-arm cost of an import
    "mujoco": ("io.myotorso",),  # optional: what wrapping surfaces change in the paths
}
#: Libraries a whole package owns: only its modules may import them.
EXCLUSIVE_PACKAGE = dict.fromkeys(("dask", "distributed", "xarray", "zarr", "SALib"), "study")


@dataclass(frozen=True)
class Import:
    importer: str  # dotted module name below spinestab ("" for the facade)
    target: str  # the spinestab module it loads ("" for the facade)
    names: tuple[str, ...]
    line: int


def module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def modules(root: Path) -> dict[str, Path]:
    return {module_name(p, root): p for p in sorted(root.rglob("*.py"))}


def layer_of(name: str) -> int | None:
    top = name.split(".")[0]
    for i, (_, prefixes) in enumerate(LAYERS):
        for prefix in prefixes:
            if name == prefix or (prefix and (top == prefix or name.startswith(prefix + "."))):
                return i
    return None


def package_of(name: str, known: dict[str, Path]) -> str:
    """The package a module belongs to: itself for a package's ``__init__``."""
    if name == "" or known[name].name == "__init__.py":
        return name
    return name.rpartition(".")[0]


def _resolve(dotted: str, known: dict[str, Path]) -> str | None:
    """The longest known module that ``dotted`` (below spinestab) names."""
    parts = dotted.split(".") if dotted else []
    while parts:
        candidate = ".".join(parts)
        if candidate in known:
            return candidate
        parts.pop()
    return "" if "" in known else None


def imports(
    name: str, path: Path, known: dict[str, Path], nodes: list[ast.AST] | None = None
) -> tuple[list[Import], set[str]]:
    """The spinestab modules a module imports, and the third-party top-level packages
    (``nodes``: every node of the module's tree, when the caller has walked it already)."""
    if nodes is None:
        nodes = list(ast.walk(ast.parse(path.read_text(encoding="utf-8"))))
    here = package_of(name, known)
    found: list[Import] = []
    external: set[str] = set()

    def add(dotted: str, names: tuple[str, ...], line: int) -> None:
        target = _resolve(dotted, known)
        if target is not None:
            found.append(Import(name, target, names, line))

    for node in nodes:
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name == "spinestab" or alias.name.startswith("spinestab."):
                    add(
                        alias.name[len("spinestab.") :] if "." in alias.name else "",
                        (),
                        node.lineno,
                    )
                else:
                    external.add(alias.name.split(".")[0])
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = here.split(".") if here else []
                base = base[: len(base) - (node.level - 1)] if node.level > 1 else base
                module = ".".join(base + ([node.module] if node.module else []))
            elif node.module == "spinestab" or (node.module or "").startswith("spinestab."):
                module = node.module[len("spinestab.") :] if "." in node.module else ""
            else:
                external.add((node.module or "").split(".")[0])
                continue
            for alias in node.names:
                sub = f"{module}.{alias.name}" if module else alias.name
                if sub in known:  # a module imported by name
                    add(sub, (), node.lineno)
                else:
                    add(module, (alias.name,), node.lineno)
        elif (
            isinstance(node, ast.Call)
            and isinstance(node.func, (ast.Attribute, ast.Name))
            and (getattr(node.func, "attr", None) or getattr(node.func, "id", None))
            in ("import_module", "__import__")
            and node.args
            and isinstance(node.args[0], ast.Constant)
            and isinstance(node.args[0].value, str)
        ):
            target = node.args[0].value
            if target == "spinestab" or target.startswith("spinestab."):
                add(target[len("spinestab.") :] if "." in target else "", (), node.lineno)
            else:
                external.add(target.split(".")[0])
    return found, external


def _module_aliases(nodes: list[ast.AST], known: dict[str, Path]) -> dict[str, str]:
    """Local names bound to imported spinestab modules (``nodes``: the module's tree)."""
    out = {}
    for node in nodes:
        if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("spinestab"):
            module = node.module[len("spinestab.") :] if "." in node.module else ""
            for alias in node.names:
                sub = f"{module}.{alias.name}" if module else alias.name
                if sub in known:
                    out[alias.asname or alias.name] = sub
        elif isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.startswith("spinestab.") and alias.asname:
                    out[alias.asname] = alias.name[len("spinestab.") :]
    return out


def violations(root: Path) -> list[str]:
    """Every breach of the contract in the package at ``root``."""
    known = modules(root)
    out: list[str] = []
    graph: dict[str, set[str]] = {m: set() for m in known}
    for name, path in known.items():
        where = f"{path.relative_to(root.parent)}"
        layer = layer_of(name)
        if layer is None:
            out.append(f"{where}: module {name!r} belongs to no layer")
            continue
        # One parse and one walk of each module serve every check below.
        nodes = list(ast.walk(ast.parse(path.read_text(encoding="utf-8"))))
        found, external = imports(name, path, known, nodes)
        for imp in found:
            graph[name].add(imp.target)
            target_layer = layer_of(imp.target)
            if target_layer is not None and target_layer > layer:
                out.append(
                    f"{where}:{imp.line}: layer {LAYERS[layer][0]!r} imports "
                    f"{'spinestab.' + imp.target if imp.target else 'spinestab'} "
                    f"(layer {LAYERS[target_layer][0]!r})"
                )
            own = package_of(name, known)
            theirs = package_of(imp.target, known)
            for n in imp.names:
                if n.startswith("_") and not n.startswith("__") and own != theirs:
                    out.append(
                        f"{where}:{imp.line}: private name {n!r} of "
                        f"spinestab.{imp.target} crosses packages"
                    )
        for package, owners in EXCLUSIVE.items():
            if package in external and name not in owners:
                allowed = " or ".join(f"spinestab.{o}" for o in owners)
                out.append(f"{where}: imports {package} (only {allowed} may)")
        for package, owner in EXCLUSIVE_PACKAGE.items():
            if package in external and not name.startswith(owner + "."):
                out.append(f"{where}: imports {package} (only spinestab.{owner}.* may)")
        aliases = _module_aliases(nodes, known)
        for node in nodes:
            if (
                isinstance(node, ast.Attribute)
                and isinstance(node.value, ast.Name)
                and node.value.id in aliases
                and node.attr.startswith("_")
                and not node.attr.startswith("__")
                and package_of(aliases[node.value.id], known) != package_of(name, known)
            ):
                out.append(
                    f"{where}:{node.lineno}: private name {node.attr!r} of "
                    f"spinestab.{aliases[node.value.id]} crosses packages"
                )
    out += [f"import cycle: {' -> '.join(c)}" for c in cycles(graph)]
    return out


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module, or a module importing
    itself (Tarjan's algorithm)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    found = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1 or v in graph.get(v, ()):
                found.append(sorted(comp))

    for v in graph:
        if v not in index:
            visit(v)
    return found


# ------------------------------------------------------------------------------ the tests


def test_the_package_keeps_its_import_contract():
    assert violations(PACKAGE) == []


def test_every_import_form_is_resolved():
    known = modules(PACKAGE)
    found, _ = imports("cli", PACKAGE / "cli.py", known)
    targets = {i.target for i in found}
    # cli imports the scenario API by name, the study modules inside functions.
    assert "scenario.document" in targets and "study.reproduce" in targets


@pytest.fixture
def copy(tmp_path):
    dst = tmp_path / "spinestab"
    shutil.copytree(PACKAGE, dst, ignore=shutil.ignore_patterns("__pycache__", "data"))
    # Clean as the package is (test_the_package_keeps_its_import_contract), so what a test
    # finds in it is what the test planted.
    return dst


def _plant(path: Path, text: str, *, at_end: bool = False) -> None:
    source = path.read_text(encoding="utf-8")
    if at_end:
        path.write_text(source + "\n" + text + "\n", encoding="utf-8")
        return
    # After the module docstring and the __future__ import, before the first definition.
    lines = source.splitlines(keepends=True)
    i = next(k for k, line in enumerate(lines) if line.startswith("from __future__"))
    lines.insert(i + 1, text + "\n")
    path.write_text("".join(lines), encoding="utf-8")


PLANTED = {
    "facade module import upward": (
        "mechanics/model.py",
        "from spinestab import cli, plot",
        "layer 'mechanics' imports",
    ),
    "facade name": (
        "mechanics/model.py",
        "from spinestab import load_model",
        "imports spinestab (layer 'facade')",
    ),
    "dotted module import": (
        "forward/simulate.py",
        "import spinestab.study.results",
        "imports spinestab.study.results",
    ),
    "from-import of a name upward": (
        "optimize/static.py",
        "from spinestab.forward.simulate import simulate",
        "layer 'optimize' imports spinestab.forward.simulate",
    ),
    "relative import": (
        "mechanics/model.py",
        "from ..study import results",
        "imports spinestab.study.results",
    ),
    "relative import of a name": (
        "io/folders.py",
        "from ..scenario.document import Scenario",
        "imports spinestab.scenario.document",
    ),
    "import inside a function": (
        "mechanics/kinematics.py",
        "def _late():\n    from spinestab.plot import FIGURES\n",
        "imports spinestab.plot",
    ),
    "type-only import": (
        "errors.py",
        "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n"
        "    from spinestab.mechanics.model import Model\n",
        "layer 'root' imports",
    ),
    "importlib with a literal": (
        "mechanics/dynamics.py",
        "import importlib\n_cli = importlib.import_module('spinestab.cli')",
        "imports spinestab.cli",
    ),
    "private name across packages": (
        "forward/simulate.py",
        "from spinestab.optimize.qp import _dual_newton",
        "private name '_dual_newton'",
    ),
    "private attribute across packages": (
        "forward/simulate.py",
        "from spinestab.optimize import qp as _qp\n_x = _qp._EPS",
        "private name '_EPS'",
    ),
    "matplotlib outside plot": ("study/results.py", "import matplotlib", "imports matplotlib"),
    "argparse outside cli": (
        "scenario/keys.py",
        "from argparse import ArgumentParser",
        "imports argparse",
    ),
    "numba outside the kernels": ("forward/engine.py", "import numba", "imports numba"),
    "dask outside study": ("forward/sweep.py", "import dask.array", "imports dask"),
    "xarray outside study": ("plot.py", "import xarray as xr", "imports xarray"),
    "zarr outside study": ("cli.py", "def _f():\n    import zarr\n", "imports zarr"),
    "a cycle inside a layer": (
        "mechanics/muscle.py",
        "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n"
        "    from spinestab.mechanics.stability import StiffnessModel\n",
        "import cycle",
    ),
}


@pytest.mark.parametrize("kind", sorted(PLANTED))
def test_a_planted_violation_is_reported(copy, kind):
    file, text, expected = PLANTED[kind]
    _plant(copy / file, text, at_end=text.startswith("def "))
    found = violations(copy)
    assert any(expected in v for v in found), (kind, found)


def test_a_module_outside_every_layer_is_reported(copy):
    (copy / "helpers.py").write_text('"""Somewhere to put things."""\n', encoding="utf-8")
    assert any("belongs to no layer" in v for v in violations(copy))


def test_a_module_importing_itself_is_a_cycle():
    assert cycles({"a": {"a"}, "b": {"a"}}) == [["a"]]
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []
