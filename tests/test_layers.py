"""The library stands alone: no module under curvvae/ imports the services (services import the library)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

LIBRARY = Path(__file__).resolve().parents[1] / "curvvae"
MODULES = sorted(LIBRARY.rglob("*.py"))


def service_imports(source: str) -> list[tuple[int, str]]:
    """(line, module) of every import of `services` or a module under it, dynamic imports by name included."""
    def is_services(name: str | None) -> bool:
        return name is not None and (name == "services" or name.startswith("services."))

    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names if is_services(a.name)]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and is_services(node.module):
            found.append((node.lineno, node.module))
        elif isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant):
            func = node.func.attr if isinstance(node.func, ast.Attribute) else getattr(node.func, "id", "")
            if func in ("import_module", "__import__") and is_services(node.args[0].value):
                found.append((node.lineno, node.args[0].value))
    return sorted(found)


def test_the_check_finds_every_kind_of_services_import():
    source = ("import services\nimport os, services.runtime.config as c\nfrom services.system.cli import main\n"
              "def f():\n    from services import planner\n    importlib.import_module('services.sim_robot')\n"
              "from servicesx import y\nfrom . import services\nimport curvvae.services_like\n")
    assert service_imports(source) == [(1, "services"), (2, "services.runtime.config"), (3, "services.system.cli"),
                                       (5, "services"), (6, "services.sim_robot")]


@pytest.mark.parametrize("path", MODULES, ids=lambda p: str(p.relative_to(LIBRARY.parent)))
def test_no_library_module_imports_the_services(path):
    assert service_imports(path.read_text()) == [], f"{path} imports the services"


def test_the_library_has_modules():
    assert len(MODULES) > 20 and LIBRARY / "cli.py" in MODULES
