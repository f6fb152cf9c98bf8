"""The layout shows the architecture: layers, no cycles, no private imports, lazy imports explained.

Every module of ``railrec/``, ``analyzers/`` (``railrec.analyzers``) and ``simulate/``
(``railrec.simulate``) is parsed with :mod:`ast` (nothing is imported). Layers, lowest first:

- **core**: the passage and station model, MCAP I/O, files, errors, digests, options, the
  analyzer contract (``railrec.analysis``): may import core only;
- **plugins**: the analyzers and the simulator: may import core and their own package;
- **applications** (CLI, commands, batch, catalog, campaign, viewer, recording, report,
  demo, import/export formats): may import anything.

A module that is in no layer fails the test: a new module is placed in a layer on purpose.
The allow-lists below are the exceptions that exist today; entries marked ``TODO(merge)``
belong to modules other branches are changing and are to be removed when those are merged
(the test fails on an entry that no longer matches anything, so the lists only shrink).
"""

from __future__ import annotations

import ast
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = {"railrec": ROOT / "railrec", "railrec.analyzers": ROOT / "analyzers",
            "railrec.simulate": ROOT / "simulate"}

# ------------------------------------------------------------------------------ the layers
#: core modules (a name stands for the module and everything below it)
CORE = ("railrec", "railrec._version", "railrec.errors", "railrec.log", "railrec.files",
        "railrec.digest", "railrec.options", "railrec.jsonutil", "railrec.schema",
        "railrec.safety", "railrec.station", "railrec.passage", "railrec.mcapio",
        "railrec.npzpassage", "railrec.repair", "railrec.analysis", "railrec.health",
        "railrec.site_health")
PLUGINS = ("railrec.analyzers", "railrec.simulate")
APPLICATIONS = ("railrec.cli", "railrec.commands", "railrec.batch", "railrec.catalog",
                "railrec.campaign", "railrec.campaign_reference", "railrec.viewer",
                "railrec.stream", "railrec.report", "railrec.demo", "railrec.formats",
                "railrec.csvimport", "railrec.daskcluster", "railrec.bounds", "railrec._warm",
                "railrec.paths", "railrec._forkserver", "railrec.builtin", "railrec.executor",
                "railrec.plugins",
                "railrec.verdicts")

#: (importer, imported): a lower layer importing a higher one, with the reason it is allowed
UPWARD_ALLOWED = {
    ("railrec.station", "railrec.simulate.params"):
        "optional: a station's [track] keys are the simulator's parameters, checked only when "
        "the simulator is installed (ImportError: numbers accepted)",
    ("railrec.analyzers.wim_basis", "railrec.simulate"):
        "WIM's response bases are computed with the vehicle-track model",
    ("railrec.analyzers.wim_basis", "railrec.simulate.engine"): "WIM bases: the model",
    ("railrec.analyzers.wim_basis", "railrec.simulate.params"): "WIM bases: track parameters",
    ("railrec.analyzers.wim_basis", "railrec.simulate.response"): "WIM bases: influence lines",
    ("railrec.analyzers.wim_calibration", "railrec.simulate.params"):
        "a calibration fits the track parameters of the model",
    ("railrec.analyzers.fda_kernels", "railrec.simulate.kernels"):
        "FDA's compile notice names the simulator's time loop (its templates come from the model)",
}

#: (importer, "module.name"): imports of another module's private name that still exist
#: none left: shared helpers have public names (the old private names stay beside them in
#: batch, viewer, csvimport, tda/fda kernels, simulate.engine/scenario for other branches)
PRIVATE_ALLOWED: set[tuple[str, str]] = set()

#: packages only the tests use: never imported by runtime code, never runtime dependencies
TEST_ONLY = {"jsonschema": "jsonschema", "mcap_protobuf": "mcap-protobuf-support",
             "hypothesis": "hypothesis", "pytest": "pytest"}

LAZY_REASON = re.compile(r"#\s*lazy:\s*\S")


# ----------------------------------------------------------------------------- the parse
@dataclass(frozen=True)
class Import:
    importer: str
    module: str          # the railrec module imported (the longest existing prefix)
    names: tuple         # names taken from it (from-imports), () for "import x"
    lazy: bool           # inside a function
    typing_only: bool    # under ``if TYPE_CHECKING:``
    line: int
    reason: bool         # a "# lazy: ..." comment on the statement or the line above


def _modules() -> dict[str, tuple[Path, bool]]:
    mods = {}
    for pkg, base in PACKAGES.items():
        for f in sorted(base.rglob("*.py")):
            parts = list(f.relative_to(base).with_suffix("").parts)
            is_pkg = parts[-1] == "__init__"
            if is_pkg:
                parts = parts[:-1]
            mods[".".join([pkg, *parts])] = (f, is_pkg)
    return mods


MODULES = _modules()


def _existing(name: str) -> str:
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name


def _parse() -> tuple[list[Import], list[tuple[str, str, str, int]], list[tuple[str, int, bool]]]:
    """All railrec imports, attribute uses ``alias._name`` of imported railrec modules, and
    every import statement inside a function (any package): (module, line, has a reason)."""
    imports: list[Import] = []
    attrs: list[tuple[str, str, str, int]] = []
    lazy_all: list[tuple[str, int, bool]] = []
    for name, (path, is_pkg) in MODULES.items():
        text = path.read_text()
        lines = text.splitlines()
        tree = ast.parse(text, str(path))
        aliases: dict[str, str] = {}

        def reason(node: ast.stmt, prev: ast.stmt | None) -> bool:
            own = "\n".join(lines[node.lineno - 1:node.end_lineno])
            above = lines[node.lineno - 2] if node.lineno >= 2 else ""
            if LAZY_REASON.search(own) or LAZY_REASON.search(above):
                return True
            # a block of consecutive import statements shares the comment of its first one
            return bool(prev is not None and isinstance(prev, (ast.Import, ast.ImportFrom))
                        and prev.end_lineno >= node.lineno - 2 and prev._lazy_reason)

        def visit(node: ast.AST, in_func: bool, typing_only: bool) -> None:
            prev = None
            for child in ast.iter_child_nodes(node):
                func = in_func or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef,
                                                     ast.Lambda))
                tc = typing_only or (isinstance(child, ast.If)
                                     and "TYPE_CHECKING" in ast.unparse(child.test))
                if isinstance(child, (ast.Import, ast.ImportFrom)):
                    child._lazy_reason = func and reason(child, prev)
                    if func and not (isinstance(child, ast.ImportFrom)
                                     and child.module == "__future__"):
                        lazy_all.append((name, child.lineno, child._lazy_reason))
                    for imp in _imports_of(name, is_pkg, child, func, tc, child._lazy_reason):
                        imports.append(imp)
                        if not imp.names:
                            aliases[_bound_name(child, imp.module)] = imp.module
                    if isinstance(child, ast.ImportFrom):
                        for a in child.names:
                            full = _resolve(name, is_pkg, child) + "." + a.name
                            if full in MODULES:
                                aliases[a.asname or a.name] = full
                    prev = child
                else:
                    prev = None
                if isinstance(child, ast.Attribute) and isinstance(child.value, ast.Name) \
                        and child.value.id in aliases and _private(child.attr):
                    attrs.append((name, aliases[child.value.id], child.attr, child.lineno))
                visit(child, func, tc)

        visit(tree, False, False)
    return imports, attrs, lazy_all


def _resolve(name: str, is_pkg: bool, node: ast.ImportFrom) -> str:
    if node.level == 0:
        return node.module or ""
    base = name.split(".") if is_pkg else name.split(".")[:-1]
    base = base[:len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _bound_name(node: ast.Import, module: str) -> str:
    for a in node.names:
        if _existing(a.name) == module:
            return a.asname or a.name.split(".")[0]
    return module


def _imports_of(name, is_pkg, node, lazy, typing_only, has_reason):
    if isinstance(node, ast.Import):
        for a in node.names:
            if a.name == "railrec" or a.name.startswith("railrec."):
                yield Import(name, _existing(a.name), (), lazy, typing_only, node.lineno,
                             has_reason)
        return
    mod = _resolve(name, is_pkg, node)
    if not (mod == "railrec" or mod.startswith("railrec.")):
        return
    plain = []
    for a in node.names:
        sub = f"{mod}.{a.name}"
        if sub in MODULES:  # "from railrec import mcapio": the module itself
            yield Import(name, sub, (), lazy, typing_only, node.lineno, has_reason)
        else:
            plain.append(a.name)
    if plain:
        yield Import(name, _existing(mod), tuple(plain), lazy, typing_only, node.lineno,
                     has_reason)


def _private(n: str) -> bool:
    return n.startswith("_") and not (n.startswith("__") and n.endswith("__"))


def _in(name: str, groups: tuple[str, ...]) -> bool:
    return any(name == g or name.startswith(g + ".") for g in groups)


def layer(name: str) -> str | None:
    # the most specific entry wins ("railrec" is core, "railrec.cli" an application)
    best, depth = None, -1
    for lay, groups in (("core", CORE), ("plugin", PLUGINS), ("app", APPLICATIONS)):
        for g in groups:
            if (name == g or name.startswith(g + ".")) and g.count(".") > depth:
                best, depth = lay, g.count(".")
    if best == "core" and depth == 0 and name != "railrec":
        return None  # only the package itself is core by the "railrec" entry
    return best


IMPORTS, ATTRS, LAZY = _parse()


# ------------------------------------------------------------------------------- tests
def test_every_module_has_a_layer():
    missing = [m for m in MODULES if layer(m) is None]
    assert not missing, f"place these modules in a layer (tests/test_layers.py): {missing}"


def test_no_upward_imports():
    rank = {"core": 0, "plugin": 1, "app": 2}
    bad, used = [], set()
    for imp in IMPORTS:
        a, b = layer(imp.importer), layer(imp.module)
        if a is None or b is None or imp.typing_only:
            continue
        same_plugin = a == b == "plugin" and _in(imp.module, tuple(
            g for g in PLUGINS if _in(imp.importer, (g,))))
        upward = rank[b] > rank[a] or (a == b == "plugin" and not same_plugin)
        if not upward:
            continue
        key = (imp.importer, imp.module)
        if key in UPWARD_ALLOWED:
            used.add(key)
            continue
        bad.append(f"{imp.importer}:{imp.line} ({a}) imports {imp.module} ({b})")
    assert not bad, "upward imports:\n" + "\n".join(bad)
    stale = set(UPWARD_ALLOWED) - used
    assert not stale, f"allow-list entries that no longer match (remove them): {sorted(stale)}"


def test_no_import_cycles():
    graph: dict[str, set[str]] = {m: set() for m in MODULES}
    for imp in IMPORTS:
        if not imp.lazy and not imp.typing_only and imp.module != imp.importer:
            graph[imp.importer].add(imp.module)
    # Tarjan's strongly connected components
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    cycles: list[list[str]] = []
    counter = [0]

    def strong(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                strong(w)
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
            if len(comp) > 1:
                cycles.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            strong(v)
    assert not cycles, f"import cycles among module-level imports: {cycles}"


def _private_uses() -> list[tuple[str, str, int]]:
    out = []
    for imp in IMPORTS:
        if imp.module == imp.importer:
            continue
        for n in imp.names:
            if _private(n):
                out.append((imp.importer, f"{imp.module}.{n}", imp.line))
        # a private module of another package ("from railrec.simulate import _kernel")
        leaf = imp.module.rpartition(".")
        if _private(leaf[2]) and not _in(imp.importer, (leaf[0],)) and leaf[2] != "_version":
            out.append((imp.importer, imp.module, imp.line))
    for importer, module, attr, line in ATTRS:
        if module != importer:
            out.append((importer, f"{module}.{attr}", line))
    return out


def test_no_private_names_of_other_modules():
    bad, used = [], set()
    for importer, what, line in _private_uses():
        if (importer, what) in PRIVATE_ALLOWED:
            used.add((importer, what))
        else:
            bad.append(f"{importer}:{line} uses {what}")
    assert not bad, "imports of another module's private name:\n" + "\n".join(sorted(set(bad)))
    stale = PRIVATE_ALLOWED - used
    assert not stale, f"allow-list entries that no longer match (remove them): {sorted(stale)}"


def test_lazy_imports_carry_a_reason():
    """Imports inside functions say why they are there (``# lazy: ...``), in every package.
    Outside the core the reasons are ``start-up (<package>)``, ``import cycle (...)``,
    ``optional dependency``, ``CLI start-up``; ``may move to the top`` marks the ones without a
    start-up reason (counted, ``-s``)."""
    bad = sorted(f"{m}:{line}" for m, line, ok in LAZY if not ok)
    todo = 0
    for name, (path, _) in MODULES.items():
        todo += path.read_text().count("may move to the top")
    print(f"imports inside functions: {len(LAZY)}; without a start-up reason (to move): {todo}")
    assert not bad, "imports inside functions without '# lazy: <reason>':\n" + "\n".join(bad)


def test_test_only_packages_stay_in_the_test_extra():
    bad = []
    for name, (path, _) in MODULES.items():
        for node in ast.walk(ast.parse(path.read_text())):
            mods = []
            if isinstance(node, ast.Import):
                mods = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                mods = [node.module]
            for m in mods:
                if m.split(".")[0] in TEST_ONLY:
                    bad.append(f"{name}:{node.lineno} imports {m}")
    assert not bad, "runtime code imports test-only packages:\n" + "\n".join(bad)
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]

    def dist(req: str) -> str:
        return re.split(r"[\s\[<>=!~;]", req, maxsplit=1)[0].lower()

    runtime = {dist(r) for r in project["dependencies"]}
    test = {dist(r) for r in project["optional-dependencies"]["test"]}
    for pkg in ("jsonschema", "mcap-protobuf-support"):
        assert pkg not in runtime, f"{pkg} is a test-only package: not a runtime dependency"
        assert pkg in test, f"{pkg} belongs in the test extra"


def test_the_checks_can_fail(tmp_path):
    """The parser sees what the rules look for (a private name, a lazy import without a
    reason, a cycle), so a passing run means something."""
    global MODULES
    saved = MODULES
    pkg = tmp_path / "railrec"
    pkg.mkdir()
    (pkg / "a.py").write_text("from railrec.b import _hidden\n\ndef f():\n    import railrec.b\n")
    (pkg / "b.py").write_text("import railrec.a\n_hidden = 1\n")
    try:
        MODULES = {"railrec.a": (pkg / "a.py", False), "railrec.b": (pkg / "b.py", False)}
        imports, _, lazy_all = _parse()
    finally:
        MODULES = saved
    assert ("railrec.a", "railrec.b", ("_hidden",), False) in \
        {(i.importer, i.module, i.names, i.lazy) for i in imports}
    lazy = [i for i in imports if i.lazy]
    assert lazy and not lazy[0].reason and lazy_all == [("railrec.a", 4, False)]
    assert ("railrec.b", "railrec.a") in {(i.importer, i.module) for i in imports if not i.lazy}
