"""The public facade ``spinestab/__init__.py``: every name of ``__all__`` resolves to the
object of the module that defines it, imported on first access (PEP 562), and ``import
spinestab`` (or the ``spinestab`` command's module) loads none of the heavy parts."""

from __future__ import annotations

import ast
import importlib
import subprocess
import sys
from pathlib import Path

import pytest

import spinestab

FACADE = Path(spinestab.__file__)


def _type_checking_imports() -> dict[str, tuple[str, ...]]:
    """The ``from m import a, b`` lines of the facade's ``if TYPE_CHECKING:`` block."""
    tree = ast.parse(FACADE.read_text(encoding="utf-8"))
    block = next(
        node
        for node in tree.body
        if isinstance(node, ast.If) and getattr(node.test, "id", None) == "TYPE_CHECKING"
    )
    return {
        node.module: tuple(alias.name for alias in node.names)
        for node in block.body
        if isinstance(node, ast.ImportFrom) and node.module
    }


def test_the_three_listings_of_the_public_names_agree():
    exports = spinestab._EXPORTS
    assert _type_checking_imports() == exports
    names = [name for group in exports.values() for name in group]
    assert len(names) == len(set(names))
    assert sorted(spinestab.__all__) == sorted(["__version__", *names])


@pytest.mark.parametrize("name", sorted(set(spinestab.__all__) - {"__version__"}))
def test_every_public_name_is_its_module_object(name):
    module = importlib.import_module(spinestab._MODULE_OF[name])
    assert getattr(spinestab, name) is getattr(module, name)
    assert name in dir(spinestab)


def test_unknown_names_and_modules():
    with pytest.raises(AttributeError, match="no attribute 'no_such_name'"):
        spinestab.no_such_name  # noqa: B018
    assert not hasattr(spinestab, "no_such_module")
    assert spinestab.kernel_cache is importlib.import_module("spinestab.kernel_cache")
    from spinestab import load_model, static_optimization  # the usual form works

    assert callable(load_model) and callable(static_optimization)


def _loaded_after(statement: str) -> set[str]:
    code = f"import sys\n{statement}\nprint(' '.join(sorted(sys.modules)))"
    out = subprocess.run(
        [sys.executable, "-c", code], check=True, capture_output=True, text=True
    ).stdout
    return set(out.split())


def test_import_loads_only_what_is_used():
    heavy = {"scipy.optimize", "numba", "matplotlib", "spinestab.optimize.static"}
    assert _loaded_after("import spinestab") & heavy == set()
    # The command's module: what `spinestab reproduce` needs before it forks the compile
    # child (the forward engine, with numba) comes after; the optimisation and the plots
    # are imported by the commands that use them.
    assert _loaded_after("import spinestab.cli") & heavy == set()
    engine = _loaded_after("import spinestab.forward.engine")
    assert "numba" in engine and "scipy.optimize" not in engine
    assert "spinestab.optimize.static" in _loaded_after("import spinestab; spinestab.simulate")
