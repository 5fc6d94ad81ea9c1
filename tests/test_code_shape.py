"""The package's shape: no import cycles (imports inside functions count), packages in layers that import only
downwards, small modules and functions, and OpenPCDet imported in one module only. Read from the source with `ast`, so nothing is imported here."""
import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "pcdet_bevmae"
MAX_MODULE_LINES = 350
MAX_FUNCTION_LINES = 60
OPENPCDET_MODULE = "pcdet_bevmae.openpcdet.bridge"
# The package's sub-packages and top-level modules, from the ground up: each may import only those before it.
# The package's own __init__ (registration on import) stands above them all.
LAYERS = ("version", "records", "defaults", "geometry", "config", "schema", "backends", "processor", "datasets",
          "checkpoints", "models", "viz", "transfer", "openpcdet", "engine", "probe", "demo")


def modules_of(package_dir):
    """{dotted name: (path, is a package __init__)} of every .py file under `package_dir`."""
    root = package_dir.parent
    found = {}
    for path in sorted(package_dir.rglob("*.py")):
        parts = list(path.relative_to(root).with_suffix("").parts)
        is_package = parts[-1] == "__init__"
        found[".".join(parts[:-1] if is_package else parts)] = (path, is_package)
    return found


def imported_names(name, is_package, node):
    """Dotted names an import statement of module `name` reaches (a `from X import y` reaches X.y when it is a
    module, else X)."""
    if isinstance(node, ast.Import):
        return [alias.name for alias in node.names]
    base = name.split(".") if is_package else name.split(".")[:-1]
    if node.level:
        base = base[:len(base) - (node.level - 1)]
        target = ".".join(base + ([node.module] if node.module else []))
    else:
        target = node.module or ""
    return [f"{target}.{alias.name}" for alias in node.names] + [target]


def import_graph(package_dir):
    modules = modules_of(package_dir)
    graph = {}
    for name, (path, is_package) in modules.items():
        edges = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                reached = imported_names(name, is_package, node)
                sub = [t for t in reached[:-1] if t in modules] if isinstance(node, ast.ImportFrom) else []
                edges.update(t for t in (sub or reached) if t in modules and t != name)
        graph[name] = edges
    return graph


def import_cycles(graph):
    """The strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on_stack, cycles = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                cycles.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return cycles


def test_the_cycle_finder_sees_a_cycle_through_a_lazy_import(tmp_path):
    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "sub" / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from .sub import b\n")
    (pkg / "sub" / "b.py").write_text("def f():\n    from ..a import g\n")
    (pkg / "c.py").write_text("from . import a\n")
    assert import_cycles(import_graph(pkg)) == [["pkg.a", "pkg.sub.b"]]


def test_no_import_cycles():
    assert import_cycles(import_graph(PACKAGE)) == []


def package_of(name):
    """The first name under the package (`pcdet_bevmae.engine.trainer` -> `engine`); None for the package itself."""
    parts = name.split(".")
    return parts[1] if len(parts) > 1 else None


def upward_imports(graph, layers):
    """The imports that run from a layer to one above it (or to one not in `layers`), as 'a -> b' lines."""
    rank = {name: i for i, name in enumerate(layers)}
    found = []
    for module, targets in sorted(graph.items()):
        source = package_of(module)
        if source is None:
            continue
        for target in sorted(targets):
            into = package_of(target)
            if into != source and (into not in rank or source not in rank or rank[into] > rank[source]):
                found.append(f"{module} -> {target}")
    return found


def test_the_layer_check_sees_an_import_running_up(tmp_path):
    pkg = tmp_path / "pkg"
    for sub in ("low", "high"):
        (pkg / sub).mkdir(parents=True)
        (pkg / sub / "__init__.py").write_text("")
    (pkg / "__init__.py").write_text("from .high import top\n")
    (pkg / "high" / "top.py").write_text("from ..low import base\n")
    (pkg / "low" / "base.py").write_text("def f():\n    from ..high.top import g\n")
    assert upward_imports(import_graph(pkg), ("low", "high")) == ["pkg.low.base -> pkg.high.top"]
    assert upward_imports(import_graph(pkg), ("high", "low")) == ["pkg.high.top -> pkg.low.base"]


def test_packages_import_only_the_layers_below():
    graph = import_graph(PACKAGE)
    assert sorted({package_of(name) for name in graph} - {None}) == sorted(LAYERS)
    assert upward_imports(graph, LAYERS) == []


def test_modules_are_small():
    long = {str(path.relative_to(PACKAGE)): n for path, _ in modules_of(PACKAGE).values()
            if (n := len(path.read_text().splitlines())) > MAX_MODULE_LINES}
    assert long == {}


def test_functions_are_small():
    long = []
    for path, _ in modules_of(PACKAGE).values():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                lines = node.end_lineno - node.lineno + 1
                if lines > MAX_FUNCTION_LINES:
                    long.append(f"{path.relative_to(PACKAGE)}:{node.lineno} {node.name} ({lines} lines)")
    assert long == []


@pytest.mark.parametrize("name", sorted(modules_of(PACKAGE)))
def test_only_the_bridge_imports_openpcdet(name):
    path, is_package = modules_of(PACKAGE)[name]
    reached = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            reached.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0:
            reached.add(node.module or "")
    pcdet = sorted(t for t in reached if t == "pcdet" or t.startswith("pcdet."))
    assert pcdet == [] or name == OPENPCDET_MODULE, f"{name} imports {pcdet}"
