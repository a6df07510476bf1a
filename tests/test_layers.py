"""The package's import layers: no module imports a layer above its own.

Lowest first: the models (flat modules and presets) < piezod.core (the only importer of the
compiled piezod._core) < piezod.hw < piezod.daemon.  Beside them: piezod.client imports only
models; piezod.offline models, core and client; piezod.testing models and client (it runs the
daemon as a subprocess); piezod.epics (the EPICS IOC, a client of the daemon) and
piezod.bluesky (the optional ophyd-async devices) models, client and testing (their benches
run a daemon); piezod.bench anything but the CLI; piezod.cli is on top.
Only piezod.bluesky imports bluesky or ophyd_async (the `bluesky` extra).

Every module under piezod/ is parsed, not imported, so an import inside a function counts as
much as one at the top.  Imports under `if TYPE_CHECKING:` load nothing and are not edges.
"""

import ast
import io
import tokenize
from pathlib import Path

PKG = Path(__file__).resolve().parent.parent / "piezod"

MODELS = {"units", "params", "gains", "metrics", "protocol", "paths", "records", "errors",
          "trajectory", "references", "presets", "loop_config"}
ALL = {"models", "core", "hw", "daemon", "client", "offline", "testing", "epics", "bluesky", "bench",
       "cli"}
# the layers each layer may import (its own included); "_core" is the compiled core
ALLOWED = {
    "models": {"models"},
    "core": {"models", "core", "_core"},
    "hw": {"models", "core", "hw"},
    "daemon": {"models", "core", "hw", "daemon"},
    "client": {"models", "client"},
    "offline": {"models", "core", "client", "offline"},
    "testing": {"models", "client", "testing"},
    "epics": {"models", "client", "testing", "epics"},
    "bluesky": {"models", "client", "testing", "bluesky"},
    "bench": ALL - {"cli"},
    "cli": ALL,
    "build": set(),           # piezod/_build.py, the cffi build script
}


def layer_of(module: str) -> str:
    """The layer of a module inside piezod ("piezod.core.rtloop" -> "core")."""
    parts = module.split(".")
    assert parts[0] == "piezod", module
    if len(parts) == 1 or parts[1] in MODELS:
        return "models"          # the package root holds only the version
    if parts[1] == "_build":
        return "build"
    if parts[1] == "_core" or parts[1] in ALL:
        return parts[1]
    raise AssertionError(f"{module}: in no layer; add it to tests/test_layers.py")


def module_name(path: Path) -> str:
    rel = path.relative_to(PKG.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def is_module(name: str) -> bool:
    """Whether piezod.a.b names a module or package in the tree (or the compiled core)."""
    parts = name.split(".")[1:]
    if parts == ["_core"]:
        return True
    p = PKG.joinpath(*parts)
    return p.with_suffix(".py").exists() or (p / "__init__.py").exists()


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _nodes(tree: ast.AST):
    """Every node but those under `if TYPE_CHECKING:` (their else branch is kept)."""
    todo = [tree]
    while todo:
        node = todo.pop()
        yield node
        if isinstance(node, ast.If) and _is_type_checking(node.test):
            todo.extend(node.orelse)
            continue
        todo.extend(ast.iter_child_nodes(node))


def imports_in(source: str, name: str, is_package: bool = False) -> list[tuple[int, str]]:
    """(line, imported module) for every import of a piezod module in the source of module
    `name`, at any depth; `from X import a` is X.a where that is a module, else X."""
    package = name if is_package else name.rpartition(".")[0]
    out = []
    for node in _nodes(ast.parse(source, name)):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[:len(base) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            for a in node.names:
                sub = f"{mod}.{a.name}"
                out.append((node.lineno, sub if mod.startswith("piezod") and is_module(sub)
                            else mod))
    return sorted({(line, m) for line, m in out if m == "piezod" or m.startswith("piezod.")})


def imports(path: Path) -> list[tuple[int, str]]:
    return imports_in(path.read_text(), module_name(path), path.name == "__init__.py")


def sources():
    files = sorted(PKG.rglob("*.py"))
    assert len(files) > 20, f"no sources under {PKG}"
    return files


def test_no_module_imports_a_layer_above_its_own():
    bad = []
    for path in sources():
        name = module_name(path)
        own = layer_of(name)
        for line, target in imports(path):
            to = layer_of(target)
            if to not in ALLOWED[own]:
                bad.append(f"{path.relative_to(PKG.parent)}:{line}: {name} imports {target}: "
                           f"{own} -> {to} is not allowed ({own} may import "
                           f"{', '.join(sorted(ALLOWED[own])) or 'no piezod module'})")
    assert not bad, "upward or sideways imports:\n" + "\n".join(bad)


def core_mentions(source: str, name: str) -> list[tuple[int, str]]:
    """The grep: where the source names piezod._core in code, in an import statement or as a
    string handed to importlib (comments and prose in docstrings do not count)."""
    found = [(line, f"imports {m}") for line, m in imports_in(source, name)
             if m == "piezod._core" or m.startswith("piezod._core.")]
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type == tokenize.STRING:
            try:
                value = ast.literal_eval(tok.string)
            except (ValueError, SyntaxError):
                continue
            if isinstance(value, str) and value.strip() in ("piezod._core", "_core"):
                found.append((tok.start[0], f"names the compiled core: {tok.string}"))
    return sorted(found)


def test_only_piezod_core_names_the_compiled_core():
    bad = []
    for path in sources():
        rel = path.relative_to(PKG.parent)
        if rel.parts[1] == "core" or rel.name == "_build.py":    # the build script makes it
            continue
        bad += [f"{rel}:{line}: {what}"
                for line, what in core_mentions(path.read_text(), module_name(path))]
    assert not bad, "only piezod/core/ may load piezod._core:\n" + "\n".join(bad)


def test_the_checker_sees_what_it_is_meant_to():
    """The parser itself: an import inside a function, a relative import, `from piezod import
    core` (a module, not a name), and an import under TYPE_CHECKING that is no edge."""
    src = ("from typing import TYPE_CHECKING\nfrom piezod import core, units\n"
           "from . import sim\nfrom .apt import codec\nfrom piezod.params import load_preset\n"
           "if TYPE_CHECKING:\n    from piezod.daemon import server\n"
           "def f():\n    import piezod.cli\n")
    assert imports_in(src, "piezod.hw.probe") == [
        (2, "piezod.core"), (2, "piezod.units"), (3, "piezod.hw.sim"), (4, "piezod.hw.apt.codec"),
        (5, "piezod.params"), (9, "piezod.cli")]
    assert imports_in("from . import rtloop\n", "piezod.core", is_package=True) == [
        (1, "piezod.core.rtloop")]
    assert [layer_of(m) for m in ("piezod", "piezod.presets", "piezod._core", "piezod.hw.apt")
            ] == ["models", "models", "_core", "hw"]
    src = ('"""Wraps piezod._core."""\nimport importlib\nfrom piezod._core import lib\n'
           'ffi = importlib.import_module("piezod._core").ffi   # piezod._core\n')
    assert [line for line, _ in core_mentions(src, "piezod.hw.probe")] == [3, 4]


OPTIONAL = ("bluesky", "ophyd_async")      # the `bluesky` extra's packages


def third_party_imports(source: str, name: str) -> list[tuple[int, str]]:
    """(line, top-level package) of every import of a non-piezod package in the source."""
    out = []
    for node in _nodes(ast.parse(source, name)):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name.split(".")[0]) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and not node.level and node.module:
            out.append((node.lineno, node.module.split(".")[0]))
    return sorted(set(out))


def test_only_piezod_bluesky_imports_the_bluesky_extra():
    bad = []
    for path in sources():
        name = module_name(path)
        if layer_of(name) == "bluesky":
            continue
        bad += [f"{path.relative_to(PKG.parent)}:{line}: imports {pkg}"
                for line, pkg in third_party_imports(path.read_text(), name) if pkg in OPTIONAL]
    assert not bad, "the bluesky extra is optional; only piezod/bluesky/ may import it:\n" + \
        "\n".join(bad)
    # the check sees an import inside a function, and not a piezod module of the same name
    src = "def f():\n    from ophyd_async.core import Device\nfrom piezod import bluesky\n"
    assert third_party_imports(src, "piezod.hw.x") == [(2, "ophyd_async"), (3, "piezod")]
