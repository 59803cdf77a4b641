"""The dependency rules of DESIGN.md section 2, read from the imports of every module.

Imports are parsed with :mod:`ast` (every ``import`` statement, also those inside functions),
so a module counts as importing what it imports anywhere. Strings are not imports: a
Gymnasium id ``sim_worker:navrl/VLN-v0`` or a ``python -m rl_service.app.cli`` command line
is how a role reaches another without importing it.

The tests have a rule of their own: no test module imports another one, nor runs one as a
program (``python -m``, a function spec, a child's source); what they share is in the
helper modules (``tests/fleet.py``, ``tests/fakes.py``, ...) and ``tests/conftest.py``.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("rl_service", "sim_worker", "inference_server", "learner")
ROLES = ("sim_worker", "inference_server", "learner")
ROOMS = ("learner.grpo", "learner.sft", "learner.eval")


def _modules() -> dict[str, Path]:
    """Every module of the packages: dotted name -> file."""
    out = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


MODULES = _modules()


def _imports(name: str, path: Path) -> set[str]:
    """The modules of ours that ``name`` imports (``from m import x``: ``m.x`` if a module)."""
    is_pkg = path.name == "__init__.py"
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: resolved against the importing package
                anchor = name.split(".")[: len(name.split(".")) - node.level + is_pkg]
                base = ".".join([*anchor, *([base] if base else [])])
            found.add(base)
            found.update(f"{base}.{a.name}" for a in node.names)
    out = set()
    for mod in found:  # the deepest module of ours each name falls in
        while mod and mod not in MODULES:
            mod = mod.rpartition(".")[0]
        if mod and mod != name:
            out.add(mod)
    return out


GRAPH = {name: _imports(name, path) for name, path in MODULES.items()}


def _within(mod: str, pkg: str) -> bool:
    return mod == pkg or mod.startswith(pkg + ".")


def _place(mod: str) -> str:
    """``app``, a role package's name, or ``core`` (the rest of ``rl_service``)."""
    if _within(mod, "rl_service.app"):
        return "app"
    return next((r for r in ROLES if _within(mod, r)), "core")


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of a directed graph as a path ``a -> ... -> a``, or None."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(n: str) -> list[str] | None:
        state[n] = 1
        path.append(n)
        for m in sorted(graph.get(n, ())):
            if state.get(m) == 1:
                return [*path[path.index(m) :], m]
            if m not in state and (found := visit(m)):
                return found
        path.pop()
        state[n] = 2
        return None

    for n in sorted(graph):
        if n not in state and (found := visit(n)):
            return found
    return None


def test_the_parser_sees_the_imports_it_should():
    # a guard for the checks below: known edges of each kind are found
    assert "learner.grpo.pool" in GRAPH["learner.eval.poolbuild"]  # from ... import at the top
    assert "learner.eval.agent" in GRAPH["learner.sft.collect"]  # inside a function
    assert "rl_service.families" in GRAPH["learner.eval.tables"]
    assert any(_within(m, "learner") for m in GRAPH["rl_service.app.cli.offline"])


def test_only_the_app_imports_more_than_one_role_package():
    many = {
        name: sorted({_place(m) for m in deps} & set(ROLES))
        for name, deps in GRAPH.items()
        if _place(name) != "app"
    }
    assert {n: r for n, r in many.items() if len(r) > 1} == {}


@pytest.mark.parametrize("role", ROLES)
def test_a_role_package_imports_no_other_role_and_not_the_app(role):
    bad = {
        name: sorted(m for m in deps if _place(m) not in ("core", role))
        for name, deps in GRAPH.items()
        if _place(name) == role
    }
    assert {n: m for n, m in bad.items() if m} == {}


def test_the_core_imports_no_role_and_not_the_app():
    bad = {
        name: sorted(m for m in deps if _place(m) != "core")
        for name, deps in GRAPH.items()
        if _place(name) == "core"
    }
    assert {n: m for n, m in bad.items() if m} == {}


def test_the_learner_rooms_have_no_circle():
    def room(mod: str) -> str | None:
        return next((r for r in ROOMS if _within(mod, r)), None)

    rooms: dict[str, set[str]] = {r: set() for r in ROOMS}
    for name, deps in GRAPH.items():
        if (src := room(name)) is not None:
            rooms[src] |= {dst for m in deps if (dst := room(m)) not in (None, src)}
    assert _cycle(rooms) is None, f"learner rooms import each other in a circle: {_cycle(rooms)}"


def test_the_learner_modules_import_each_other_without_a_circle():
    learner = {n: {m for m in d if _within(m, "learner")} for n, d in GRAPH.items()}
    learner = {n: d for n, d in learner.items() if _within(n, "learner")}
    for pkg in ("learner", *ROOMS):  # a package's __init__ is not a step of a circle
        learner.pop(pkg, None)
        for deps in learner.values():
            deps.discard(pkg)
    assert _cycle(learner) is None, f"learner modules import in a circle: {_cycle(learner)}"


# --- tests: no test module imports another -------------------------------------------------

TESTS = ROOT / "tests"
# a test module in a string: the whole string ("tests.test_x", "tests.test_x.main"), or after
# `python -m`, `from` or `import` (a child's source); prose ("see test_x.py") is not
_MODULE = re.compile(r"(?:tests\.)?test_\w+(?:\.\w+)*")
_RUN_OR_IMPORT = re.compile(r"(?:-m|\bfrom|\bimport)\s+((?:tests\.)?test_\w+)")


def _test_module_uses(source: str, test_modules: set[str]) -> set[str]:
    """The test modules (``test_x`` of ``test_modules``) that ``source`` imports or runs."""
    found: set[str] = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative, from within the tests package
                base = ".".join(["tests", *([base] if base else [])])
            found.add(base)
            found.update(f"{base}.{a.name}" for a in node.names)
        elif isinstance(node, ast.Constant) and isinstance(node.value, str):
            if _MODULE.fullmatch(node.value):
                found.add(node.value)
            found.update(_RUN_OR_IMPORT.findall(node.value))
    out = set()
    for name in found:
        parts = name.split(".")
        if parts[0] == "tests":
            parts = parts[1:]
        if parts and parts[0] in test_modules:
            out.add(parts[0])
    return out


def test_the_test_import_check_sees_what_it_should():
    known = {"test_a", "test_b"}
    src = (
        "from tests.test_a import x\n"
        "def f():\n"
        "    from tests import test_b as b\n"
        "    import tests.test_a\n"
        "    from . import test_b\n"
        "    cmd = ['python', '-m', 'tests.test_b', 'DIR']\n"
        "    code = 'import sys\\nfrom test_a import helper'\n"
        "    spec = 'tests.test_a.main'\n"
    )
    assert _test_module_uses(src, known) == known
    helpers = "from tests.fleet import Fleet\nimport tests.fakes\ndoc = 'see tests/test_a.py'\n"
    assert _test_module_uses(helpers, known) == set()


def test_no_test_module_imports_or_runs_another():
    test_modules = {p.stem for p in TESTS.glob("test_*.py")}
    wrong = {}
    for path in sorted(TESTS.glob("*.py")):
        uses = _test_module_uses(path.read_text(), test_modules)
        if uses:
            wrong[path.name] = sorted(uses)
    assert wrong == {}, (
        f"test modules import (or run) other test modules: {wrong}; move what they share "
        "to a helper module (tests/fleet.py) or a fixture of tests/conftest.py"
    )
