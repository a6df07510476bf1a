"""Shared fixtures, and the markers put on every collected test here, so that no test module
has to carry them (they are registered in pyproject.toml; `pytest -m "not e2e and not hil"`
is the fast, in-process set):

- `hil`: the tests of test_apt_hil.py (the daemon on the APT emulator);
- `e2e`: the test starts a daemon or another subprocess: it uses a fixture that does
  (E2E_FIXTURES, or any fixture whose code does), or its code, or a function of the tests'
  it calls, uses `subprocess` or piezod.testing;
- `timing`: the test asserts on a wall-clock bound: an `assert` (or an `if` that raises
  AssertionError) on a reading of the clock or a value computed from one.
"""

from __future__ import annotations

import ast
import inspect
import os
import textwrap
import types
from pathlib import Path

import pytest

from piezod.params import load_preset

HIL_MODULES = {"test_apt_hil.py", "test_apt_safety.py", "test_envelope_apt.py"}
E2E_FIXTURES = {"daemon", "client", "rig"}      # test_daemon.py's daemon, test_apt_hil.py's rig
E2E_NAMES = {"subprocess", "Popen", "multiprocessing"}
E2E_PACKAGES = ("piezod.testing",)
CLOCKS = {"monotonic", "monotonic_ns", "perf_counter", "perf_counter_ns", "time", "time_ns"}


def pytest_sessionstart(session):
    """With PIEZOD_TEST_INSTALLED=1 (CI), the package under test must be the installed one."""
    if os.environ.get("PIEZOD_TEST_INSTALLED") == "1":
        import piezod

        tree = Path(__file__).resolve().parent.parent
        where = Path(piezod.__file__).resolve()
        if tree in where.parents:
            raise pytest.UsageError(f"piezod is imported from the source tree ({where}), "
                                    f"not from the installed wheel")


@pytest.fixture(scope="session")
def pk4():
    return load_preset("pk4fyc2")


@pytest.fixture(scope="session")
def paper():
    return load_preset("paper")


def _codes(code: types.CodeType):
    """A code object and those of the functions, lambdas and comprehensions inside it."""
    yield code
    for c in code.co_consts:
        if isinstance(c, types.CodeType):
            yield from _codes(c)


def _local_functions(fn, seen: set) -> list:
    """fn, and the functions of the test tree it calls by a global name, transitively."""
    fn = inspect.unwrap(fn)
    code = getattr(fn, "__code__", None)
    if code is None or code in seen:
        return []
    seen.add(code)
    out = [fn]
    g = getattr(fn, "__globals__", {})
    for c in _codes(code):
        for name in c.co_names:
            obj = g.get(name)
            if isinstance(obj, types.FunctionType) and _in_tests(obj):
                out += _local_functions(obj, seen)
    return out


def _in_tests(obj) -> bool:
    mod = getattr(obj, "__module__", "") or ""
    return mod.startswith("test_") or mod in ("helpers", "conftest")


def _starts_processes(fn) -> bool:
    for f in _local_functions(fn, set()):
        g = f.__globals__
        for c in _codes(f.__code__):
            for name in c.co_names:
                if name in E2E_NAMES:
                    return True
                mod = getattr(g.get(name), "__module__", None) or ""
                if isinstance(g.get(name), types.ModuleType):
                    mod = g[name].__name__
                if mod.startswith(E2E_PACKAGES):
                    return True
    return False


def _reads_clock(node: ast.AST, tainted: set[str]) -> bool:
    for n in ast.walk(node):
        if isinstance(n, ast.Call):
            f = n.func
            name = f.attr if isinstance(f, ast.Attribute) else getattr(f, "id", None)
            if name in CLOCKS:
                return True
        if isinstance(n, ast.Name) and n.id in tainted:
            return True
    return False


def _raises_assertion(body: list[ast.stmt]) -> bool:
    """Whether the block raises AssertionError or calls pytest.fail."""
    for n in (n for stmt in body for n in ast.walk(stmt)):
        if isinstance(n, ast.Raise) and n.exc is not None and any(
                isinstance(x, ast.Name) and x.id == "AssertionError" for x in ast.walk(n.exc)):
            return True
        if isinstance(n, ast.Call) and isinstance(n.func, ast.Attribute) and n.func.attr == "fail":
            return True
    return False


def _asserts_on_the_clock(fn) -> bool:
    try:
        tree = ast.parse(textwrap.dedent(inspect.getsource(inspect.unwrap(fn))))
    except (OSError, TypeError, SyntaxError):
        return False
    tainted: set[str] = set()
    for _ in range(3):             # values computed from values computed from the clock
        for n in ast.walk(tree):
            if isinstance(n, (ast.Assign, ast.AugAssign, ast.AnnAssign, ast.NamedExpr)) \
                    and n.value is not None and _reads_clock(n.value, tainted):
                targets = n.targets if isinstance(n, ast.Assign) else [n.target]
                tainted |= {t.id for tg in targets for t in ast.walk(tg)
                            if isinstance(t, ast.Name)}
    for n in ast.walk(tree):
        if isinstance(n, ast.Assert) and _reads_clock(n.test, tainted):
            return True
        if isinstance(n, (ast.If, ast.While)) and _reads_clock(n.test, tainted) \
                and _raises_assertion(n.body):
            return True
    return False


def _fixture_functions(item) -> list:
    info = getattr(item, "_fixtureinfo", None)
    defs = getattr(info, "name2fixturedefs", {}) or {}
    return [d.func for name in item.fixturenames for d in defs.get(name, ())
            if _in_tests(d.func)]


def pytest_collection_modifyitems(config, items):
    cache: dict = {}

    def cached(check, fn):
        key = (check, fn)
        if key not in cache:
            cache[key] = check(fn)
        return cache[key]

    for item in items:
        fn = getattr(item, "function", None)
        if fn is None:
            continue
        fixtures = _fixture_functions(item)
        if item.path.name in HIL_MODULES:
            item.add_marker(pytest.mark.hil)
        if (item.path.name in HIL_MODULES or E2E_FIXTURES & set(item.fixturenames)
                or any(cached(_starts_processes, f) for f in [fn, *fixtures])):
            item.add_marker(pytest.mark.e2e)
        if any(cached(_asserts_on_the_clock, f)
               for f in _local_functions(fn, set()) + fixtures):
            item.add_marker(pytest.mark.timing)
