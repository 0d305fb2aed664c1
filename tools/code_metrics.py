"""Measures the package's structure (issue 23's goals): import cycles, private names used across
modules, imports inside functions, module/function/class sizes and the disturbance box's walk.

    .venv/bin/python tools/code_metrics.py
    .venv/bin/python tools/code_metrics.py --root /tmp/base --json /tmp/metrics_before.json

Static: every file is parsed with ``ast``, nothing is imported, so it measures any checkout of
the project. Scopes: the package folder (``drake_funnels/``), ``tools/``, ``diagrams/`` and
``tests/`` under ``--root``.

1. Import cycles among the package's modules: strongly connected components (Tarjan) of more
   than one module of the import graph, once for module-level imports (not those under
   ``if TYPE_CHECKING:``) and once with the imports inside functions added. ``from pkg.x import
   y`` is an edge to ``pkg.x.y`` when that is a module, else to ``pkg.x`` (a package is its
   ``__init__.py``); the implicit import of a module's parent packages is not an edge.
2. Private names (``_x``, not dunders) of the package used outside the module that defines
   them: ``from pkg.a import _b``, ``mod._b`` on a name bound to a package module, and
   ``getattr``/``setattr``/``monkeypatch.setattr`` with the name as a string; counted for the
   package, tools (with diagrams) and tests.
3. Import statements inside functions, per file, each with the comment on its lines or on the
   comment line above it or above its ``try:`` (the reason an import may sit in a function; a
   block of consecutive imports shares the comment of its first), and
   whether a ``try`` around it catches ``ImportError`` (an optional dependency).
4. Sizes: module lines (``wc -l``), functions and methods (``end_lineno - lineno + 1`` from the
   ``def`` line, nested functions counted within their parent), classes; the median module size
   over non-empty modules, leaving out ``__init__.py`` files that only re-export.
5. The disturbance box's walk (package, tools, diagrams): assignments to the robot constant
   (define), binary operations with the constant as an operand (derive), and reads of the
   constant or of an object's ``disturbance_bound`` attribute (re-read). Reads through ``self``
   and reads of ``.disturbance`` (often a signal or symbolic variables) are listed apart, not
   counted.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import io
import json
import statistics
import sys
import tokenize
from pathlib import Path

from drake_funnels import cli

FUNCTION_NODES = (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)
#: Modules longer than this [lines] are reported (the design's "at most ~600").
MODULE_LINE_LIMIT = 600
#: Functions longer than these [lines] are counted.
FUNCTION_LINE_THRESHOLDS = (50, 100, 200)
TOP = 10
STRING_ACCESSORS = ("getattr", "setattr", "hasattr", "delattr")


@dataclasses.dataclass
class SourceFile:
    """One parsed file: ``rel`` its path under the root (POSIX), ``module`` its dotted name when
    it is in the package (a package's ``__init__.py`` is the package), ``comments`` the comment
    text per line and ``comment_lines`` the lines that hold only a comment."""

    rel: str
    module: str | None
    text: str
    tree: ast.Module
    comments: dict[int, str]
    comment_lines: set[int]
    lines: list[str] = dataclasses.field(init=False, repr=False)

    def __post_init__(self):
        self.lines = self.text.splitlines()

    @property
    def is_init(self) -> bool:
        return self.rel.endswith("__init__.py")

    def at(self, node: ast.AST) -> str:
        return f"{self.rel}:{node.lineno}"

    def line(self, lineno: int) -> str:
        """Line ``lineno`` (1-based), stripped; empty outside the file."""
        return self.lines[lineno - 1].strip() if 0 < lineno <= len(self.lines) else ""


@dataclasses.dataclass
class ImportSite:
    """An import statement with ``function`` the qualified name of the function it sits in
    (None at module level), ``type_checking`` whether it is under ``if TYPE_CHECKING:`` and
    ``guarded`` whether it is in a ``try:`` that catches ``ImportError``."""

    node: ast.Import | ast.ImportFrom
    function: str | None
    type_checking: bool
    guarded: bool = False


@dataclasses.dataclass
class Binding:
    """What one imported name refers to: ``target`` the package module it resolves to, ``name``
    the attribute imported from it (None when the name is the module itself), ``local`` the name
    bound in the importing file and ``bound_to`` the package module that name refers to (None
    when it is not a module: ``import pkg.a.b`` binds ``pkg``)."""

    target: str
    name: str | None
    local: str
    bound_to: str | None = None


# ---- reading the tree ------------------------------------------------------------------------


def _comments(text: str) -> tuple[dict[int, str], set[int]]:
    comments, alone = {}, set()
    try:
        for token in tokenize.generate_tokens(io.StringIO(text).readline):
            if token.type == tokenize.COMMENT:
                line = token.start[0]
                comments[line] = token.string.lstrip("#").strip()
                if token.line.strip().startswith("#"):
                    alone.add(line)
    except (tokenize.TokenError, SyntaxError):
        pass
    return comments, alone


def _module_name(rel: Path) -> str:
    parts = list(rel.with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def load_files(root: Path, folder: str, package: str) -> list[SourceFile]:
    """The ``.py`` files under ``root/folder`` (sorted; caches and virtual environments left
    out), parsed; files of the package get their module name."""
    files = []
    base = root / folder
    if not base.is_dir():
        return files
    for path in sorted(base.rglob("*.py")):
        rel = path.relative_to(root)
        if any(part in ("__pycache__", ".venv") or part.startswith(".") for part in rel.parts):
            continue
        text = path.read_text(encoding="utf-8")
        try:
            tree = ast.parse(text, filename=str(rel))
        except SyntaxError as error:
            print(f"warning: {rel} skipped: {error}", file=sys.stderr)
            continue
        module = _module_name(rel) if folder == package else None
        files.append(SourceFile(rel.as_posix(), module, text, tree, *_comments(text)))
    return files


def _names(node: ast.AST, names: tuple[str, ...]) -> bool:
    """Whether ``node`` is the name ``names[i]`` or an attribute ``x.names[i]``."""
    return (isinstance(node, ast.Name) and node.id in names) or (
        isinstance(node, ast.Attribute) and node.attr in names
    )


def _is_type_checking(test: ast.expr) -> bool:
    return _names(test, ("TYPE_CHECKING",))


def _catches_import_error(node: ast.Try) -> bool:
    for handler in node.handlers:
        caught = handler.type
        names = caught.elts if isinstance(caught, ast.Tuple) else [caught]
        if any(_names(n, ("ImportError", "ModuleNotFoundError")) for n in names if n):
            return True
    return False


def import_sites(node: ast.AST, function=None, type_checking=False, guarded=False):
    """Yields the :class:`ImportSite` of every import statement under ``node``."""
    if isinstance(node, ast.Import | ast.ImportFrom):
        yield ImportSite(node, function, type_checking, guarded)
        return
    if isinstance(node, ast.If) and _is_type_checking(node.test):
        for stmt in node.body:
            yield from import_sites(stmt, function, True, guarded)
        for stmt in node.orelse:
            yield from import_sites(stmt, function, type_checking, guarded)
        return
    if isinstance(node, ast.Try | ast.TryStar) and _catches_import_error(node):
        for stmt in node.body:
            yield from import_sites(stmt, function, type_checking, True)
        for stmt in [*node.handlers, *node.orelse, *node.finalbody]:
            yield from import_sites(stmt, function, type_checking, guarded)
        return
    if isinstance(node, FUNCTION_NODES):
        name = getattr(node, "name", "<lambda>")
        function = f"{function}.{name}" if function else name
        guarded = False
    for child in ast.iter_child_nodes(node):
        yield from import_sites(child, function, type_checking, guarded)


def _longest_module(dotted: str, modules: set[str]) -> str | None:
    parts = dotted.split(".")
    while parts and ".".join(parts) not in modules:
        parts.pop()
    return ".".join(parts) if parts else None


def _from_base(node: ast.ImportFrom, source: SourceFile) -> str | None:
    if not node.level:
        return node.module
    if source.module is None:
        return None
    parts = source.module.split(".")
    if not source.is_init:
        parts.pop()
    if node.level > 1:
        parts = parts[: len(parts) - (node.level - 1)]
    return ".".join([*parts, node.module] if node.module else parts)


def bindings(node: ast.Import | ast.ImportFrom, source: SourceFile, modules: set[str]):
    """The :class:`Binding` of each name the import statement takes from the package."""
    found = []
    if isinstance(node, ast.Import):
        for alias in node.names:
            target = _longest_module(alias.name, modules)
            if target is None:
                continue
            if alias.asname:
                found.append(Binding(target, None, alias.asname, target))
            else:
                top = alias.name.split(".")[0]
                found.append(Binding(target, None, top, top if top in modules else None))
        return found
    base = _from_base(node, source)
    if base is None:
        return found
    base_module = _longest_module(base, modules)
    for alias in node.names:
        local = alias.asname or alias.name
        if f"{base}.{alias.name}" in modules:
            module = f"{base}.{alias.name}"
            found.append(Binding(module, None, local, module))
        elif base_module is not None:
            found.append(Binding(base_module, alias.name, local))
    return found


# ---- 1. import cycles ------------------------------------------------------------------------


def strongly_connected(graph: dict[str, set[str]]) -> list[list[str]]:
    """Tarjan's strongly connected components of ``graph`` (iterative), each sorted."""
    index, low, on_stack, stack, components = {}, {}, set(), [], []
    for start in sorted(graph):
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = len(index)
        stack.append(start)
        on_stack.add(start)
        while work:
            node, successors = work[-1]
            successor = next(successors, None)
            if successor is None:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[node])
                if low[node] == index[node]:
                    component = []
                    while True:
                        member = stack.pop()
                        on_stack.discard(member)
                        component.append(member)
                        if member == node:
                            break
                    components.append(sorted(component))
            elif successor not in index:
                index[successor] = low[successor] = len(index)
                stack.append(successor)
                on_stack.add(successor)
                work.append((successor, iter(sorted(graph.get(successor, ())))))
            elif successor in on_stack:
                low[node] = min(low[node], index[successor])
    return components


def import_edges(files: list[SourceFile], modules: set[str]) -> list[dict]:
    """Every edge between two package modules: ``from``, ``to``, ``at`` (file:line),
    ``in_function``, ``type_checking``."""
    edges = {}
    for source in files:
        for site in import_sites(source.tree):
            for binding in bindings(site.node, source, modules):
                if binding.target != source.module:
                    edge = {
                        "from": source.module,
                        "to": binding.target,
                        "at": source.at(site.node),
                        "in_function": site.function is not None,
                        "type_checking": site.type_checking,
                    }
                    edges[edge["from"], edge["to"], edge["at"]] = edge
    return list(edges.values())


def cycles(edges: list[dict], modules: set[str]) -> list[dict]:
    """The components of more than one module of the graph of ``edges``, with their edges."""
    graph = {module: set() for module in modules}
    for edge in edges:
        graph[edge["from"]].add(edge["to"])
    found = []
    for component in strongly_connected(graph):
        if len(component) > 1:
            members = set(component)
            inner = [e for e in edges if e["from"] in members and e["to"] in members]
            found.append({"modules": component, "edges": inner})
    return sorted(found, key=lambda c: c["modules"])


def measure_cycles(files: list[SourceFile], modules: set[str]) -> dict:
    edges = import_edges(files, modules)
    runtime = [e for e in edges if not e["type_checking"]]
    return {
        "module_level": cycles([e for e in runtime if not e["in_function"]], modules),
        "with_function_imports": cycles(runtime, modules),
        "num_edges": len(runtime),
        "num_type_checking_edges": len(edges) - len(runtime),
    }


# ---- 2. private names across modules ---------------------------------------------------------


def _is_private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def _module_bindings(source: SourceFile, modules: set[str]) -> dict[str, str]:
    return {
        binding.local: binding.bound_to
        for site in import_sites(source.tree)
        for binding in bindings(site.node, source, modules)
        if binding.bound_to is not None
    }


def _resolve(expr: ast.expr, bound: dict[str, str], modules: set[str]) -> str | None:
    if isinstance(expr, ast.Name):
        return bound.get(expr.id)
    if isinstance(expr, ast.Attribute):
        parent = _resolve(expr.value, bound, modules)
        if parent is not None and f"{parent}.{expr.attr}" in modules:
            return f"{parent}.{expr.attr}"
    return None


def _string_access(node: ast.Call, bound, modules, package) -> tuple[str, str] | None:
    """``(module, name)`` of ``getattr(mod, "_x")``-like and ``monkeypatch.setattr("pkg.m._x",
    ...)`` calls, else None."""
    func, args = node.func, node.args
    name = func.id if isinstance(func, ast.Name) else getattr(func, "attr", None)
    if name not in STRING_ACCESSORS or not args:
        return None
    first = args[0]
    if isinstance(first, ast.Constant) and isinstance(first.value, str):
        if name == "setattr" and first.value.startswith(f"{package}."):
            module, _, attr = first.value.rpartition(".")
            return _longest_module(module, modules), attr
        return None
    module = _resolve(first, bound, modules)
    second = args[1] if len(args) > 1 else None
    if module and isinstance(second, ast.Constant) and isinstance(second.value, str):
        return module, second.value
    return None


def private_uses(source: SourceFile, modules: set[str], package: str) -> list[dict]:
    """The package's private names that ``source`` uses from another module."""
    found = []

    def add(node, module, name, kind):
        if module and _is_private(name) and module != source.module:
            found.append({"at": source.at(node), "module": module, "name": name, "kind": kind})

    for site in import_sites(source.tree):
        for binding in bindings(site.node, source, modules):
            if binding.name is not None:
                add(site.node, binding.target, binding.name, "import")
            elif binding.target != source.module:
                parent, _, last = binding.target.rpartition(".")
                if isinstance(site.node, ast.ImportFrom):
                    add(site.node, parent, last, "import")
    bound = _module_bindings(source, modules)
    for node in ast.walk(source.tree):
        if isinstance(node, ast.Attribute) and _is_private(node.attr):
            add(node, _resolve(node.value, bound, modules), node.attr, "attribute")
        elif isinstance(node, ast.Call):
            access = _string_access(node, bound, modules, package)
            if access:
                add(node, *access, "string")
    return sorted(found, key=lambda f: _sort_key(f["at"]))


def _sort_key(at: str) -> tuple[str, int]:
    path, _, line = at.rpartition(":")
    return path, int(line)


def measure_private(files: list[SourceFile], modules: set[str], package: str) -> dict:
    occurrences = [use for source in files for use in private_uses(source, modules, package)]
    kinds = {}
    for use in occurrences:
        kinds[use["kind"]] = kinds.get(use["kind"], 0) + 1
    distinct = sorted({f"{use['module']}.{use['name']}" for use in occurrences})
    return {
        "total": len(occurrences),
        "distinct": len(distinct),
        "by_kind": kinds,
        "names": distinct,
        "occurrences": occurrences,
    }


# ---- 3. imports inside functions -------------------------------------------------------------


def _comment_for(source: SourceFile, node: ast.stmt) -> str | None:
    for line in range(node.lineno, node.end_lineno + 1):
        if line in source.comments:
            return source.comments[line]
    above = node.lineno - 1
    if source.line(above) == "try:":  # a guarded import's reason sits above its try
        above -= 1
    return source.comments[above] if above in source.comment_lines else None


def measure_function_imports(files: list[SourceFile], modules: set[str]) -> dict:
    occurrences, per_file = [], {}
    for source in files:
        previous = None  # (function, last line, comment) of the import just before
        for site in import_sites(source.tree):
            if site.function is None:
                continue
            own = bool(bindings(site.node, source, modules))
            comment = _comment_for(source, site.node)
            if comment is None and previous is not None:
                # a block of imports shares the reason written beside its first line
                function, last, shared = previous
                between = range(last + 1, site.node.lineno)
                if function == site.function and all(not source.line(i) for i in between):
                    comment = shared
            previous = (site.function, site.node.end_lineno, comment)
            occurrences.append(
                {
                    "at": source.at(site.node),
                    "function": site.function,
                    "statement": " ".join(ast.unparse(site.node).split()),
                    "own": own,
                    "comment": comment,
                    "guarded": site.guarded,
                }
            )
            counts = per_file.setdefault(source.rel, {"total": 0, "own": 0, "commented": 0})
            counts["total"] += 1
            counts["own"] += own
            counts["commented"] += comment is not None
    return {
        "total": len(occurrences),
        "own": sum(o["own"] for o in occurrences),
        "commented": sum(o["comment"] is not None for o in occurrences),
        "guarded": sum(o["guarded"] for o in occurrences),
        "per_file": dict(sorted(per_file.items(), key=lambda kv: (-kv[1]["total"], kv[0]))),
        "occurrences": occurrences,
    }


# ---- 4. sizes --------------------------------------------------------------------------------


def definitions(tree: ast.Module):
    """Yields ``(qualified name, node)`` of every function, method and class."""
    work = [(node, "") for node in tree.body]
    while work:
        node, prefix = work.pop()
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
            name = f"{prefix}{node.name}"
            yield name, node
            prefix = f"{name}."
        work.extend((child, prefix) for child in ast.iter_child_nodes(node))


def only_reexports(source: SourceFile) -> bool:
    """True when the module holds nothing but a docstring, imports and ``__all__``."""

    def allowed(stmt: ast.stmt) -> bool:
        if isinstance(stmt, ast.Import | ast.ImportFrom):
            return True
        if isinstance(stmt, ast.Expr):
            return isinstance(stmt.value, ast.Constant)
        if isinstance(stmt, ast.Assign):
            return all(isinstance(t, ast.Name) and t.id == "__all__" for t in stmt.targets)
        if isinstance(stmt, ast.AnnAssign | ast.AugAssign):
            return isinstance(stmt.target, ast.Name) and stmt.target.id == "__all__"
        return False

    return all(allowed(stmt) for stmt in source.tree.body)


def measure_sizes(files: list[SourceFile]) -> dict:
    modules = [{"file": s.rel, "lines": s.text.count("\n")} for s in files]
    functions, classes = [], []
    for source in files:
        for name, node in definitions(source.tree):
            entry = {
                "at": source.at(node),
                "name": name,
                "lines": node.end_lineno - node.lineno + 1,
            }
            (classes if isinstance(node, ast.ClassDef) else functions).append(entry)
    counted = [
        entry["lines"]
        for entry, source in zip(modules, files, strict=True)
        if source.text.strip() and not (source.is_init and only_reexports(source))
    ]

    def largest(entries):
        return sorted(entries, key=lambda e: (-e["lines"], e.get("at", e.get("file"))))[:TOP]

    return {
        "num_modules": len(modules),
        "total_lines": sum(m["lines"] for m in modules),
        "largest_modules": largest(modules),
        "modules_over_limit": sorted(
            (m for m in modules if m["lines"] > MODULE_LINE_LIMIT), key=lambda m: -m["lines"]
        ),
        "median_module_lines": statistics.median(counted) if counted else None,
        "median_of": len(counted),
        "num_functions": len(functions),
        "largest_functions": largest(functions),
        "functions_over": {
            str(limit): sum(f["lines"] > limit for f in functions)
            for limit in FUNCTION_LINE_THRESHOLDS
        },
        "num_classes": len(classes),
        "largest_classes": largest(classes),
    }


# ---- 5. the disturbance box's walk -----------------------------------------------------------


#: The walk's groups: counted (define, derive, re-read), and listed for a reader to judge.
WALK_GROUPS = ("define", "derive", "re-read", "re-read?", "self")


def _outermost(node: ast.expr, parents: dict) -> ast.expr:
    """``node`` with the attribute reads on it: ``C.half_widths`` for the constant ``C``."""
    while isinstance(parents.get(id(node)), ast.Attribute):
        node = parents[id(node)]
    return node


def _constant_use(node: ast.expr, parents: dict) -> str:
    """define, derive or re-read: how the expression that holds the constant ``node`` uses it.
    A binary operation on it (``f * C``, ``f * C.half_widths``) or a method call on it with
    arguments (``C.scaled(f)``) derives a new box."""
    if isinstance(getattr(node, "ctx", None), ast.Store):
        return "define"
    outer = _outermost(node, parents)
    parent = parents.get(id(outer))
    if isinstance(parent, ast.BinOp):
        return "derive"
    is_call = isinstance(parent, ast.Call) and parent.func is outer and outer is not node
    return "derive" if is_call and (parent.args or parent.keywords) else "re-read"


def disturbance_walk(source: SourceFile, constants, attributes, listed) -> list[dict]:
    """The occurrences in ``source`` of the constants (define, derive, re-read) and of reads of
    the attributes (re-read; ``self`` when read through ``self``; ``re-read?`` for ``listed``
    attributes, which may name something else than the box)."""
    parents = {
        id(child): node for node in ast.walk(source.tree) for child in ast.iter_child_nodes(node)
    }
    found = []
    for node in ast.walk(source.tree):
        if _names(node, constants):
            group, shown = _constant_use(node, parents), node
            if group == "derive":
                shown = parents[id(_outermost(node, parents))]
        elif isinstance(node, ast.Attribute) and node.attr in attributes + listed:
            if not isinstance(node.ctx, ast.Load):
                continue
            shown = node
            if isinstance(node.value, ast.Name) and node.value.id == "self":
                group = "self"
            else:
                group = "re-read" if node.attr in attributes else "re-read?"
        else:
            continue
        found.append(
            {
                "at": source.at(node),
                "group": group,
                "what": ast.unparse(shown),
                "line": source.line(node.lineno),
            }
        )
    return sorted(found, key=lambda f: _sort_key(f["at"]))


def measure_disturbance(scopes: dict[str, list[SourceFile]], constants, attributes, listed):
    occurrences, totals = [], {}
    for scope, files in scopes.items():
        for source in files:
            for occurrence in disturbance_walk(source, constants, attributes, listed):
                occurrences.append({**occurrence, "scope": scope})
                key = (scope, occurrence["group"])
                totals[key] = totals.get(key, 0) + 1
    groups = WALK_GROUPS
    return {
        "constants": list(constants),
        "attributes": list(attributes),
        "listed_attributes": list(listed),
        "totals": {g: sum(n for (_, gg), n in totals.items() if gg == g) for g in groups},
        "by_scope": {scope: {g: totals.get((scope, g), 0) for g in groups} for scope in scopes},
        "occurrences": {g: [o for o in occurrences if o["group"] == g] for g in groups},
    }


# ---- the report ------------------------------------------------------------------------------


def measure(
    root: Path,
    package: str = "drake_funnels",
    constants: tuple[str, ...] = ("DISTURBANCE_BOUND", "DISTURBANCE_BOX"),
    attributes: tuple[str, ...] = ("disturbance_bound", "disturbance_box"),
    listed: tuple[str, ...] = ("disturbance",),
) -> dict:
    """All five measurements of the tree at ``root`` (module docstring) as a JSON-ready dict."""
    scopes = {name: load_files(root, name, package) for name in (package, "tools", "diagrams")}
    tests = load_files(root, "tests", package)
    source = scopes[package]
    modules = {s.module for s in source}
    modules |= {m.rsplit(".", k)[0] for m in modules for k in range(1, m.count(".") + 1)}
    tools = scopes["tools"] + scopes["diagrams"]
    return {
        "root": str(root),
        "package": package,
        "num_files": {**{k: len(v) for k, v in scopes.items()}, "tests": len(tests)},
        "import_cycles": measure_cycles(source, modules),
        "private_names": {
            "package": measure_private(source, modules, package),
            "tools": measure_private(tools, modules, package),
            "tests": measure_private(tests, modules, package),
        },
        "function_imports": {
            "package": measure_function_imports(source, modules),
            "tools": measure_function_imports(tools, modules),
        },
        "sizes": measure_sizes(source),
        "disturbance_walk": measure_disturbance(
            {"package": source, "tools": scopes["tools"], "diagrams": scopes["diagrams"]},
            tuple(constants),
            tuple(attributes),
            tuple(listed),
        ),
    }


def _cycle_lines(title: str, found: list[dict]) -> list[str]:
    lines = [f"  {title}: {len(found)}"]
    for cycle in found:
        lines.append("    " + " <-> ".join(cycle["modules"]))
        lines += [f"      {e['at']}  {e['from']} -> {e['to']}" for e in cycle["edges"]]
    return lines


def report_text(metrics: dict) -> str:
    """``metrics`` (:func:`measure`) as a readable report."""
    out = [f"code metrics of {metrics['root']} (package {metrics['package']})"]
    out.append("files: " + ", ".join(f"{k} {v}" for k, v in metrics["num_files"].items()))
    cyc = metrics["import_cycles"]
    out += ["", "1. import cycles (components of more than one module)"]
    out += _cycle_lines("module-level imports", cyc["module_level"])
    out += _cycle_lines("with imports inside functions", cyc["with_function_imports"])
    out.append(
        f"  ({cyc['num_edges']} import edges, {cyc['num_type_checking_edges']} more under "
        "TYPE_CHECKING left out)"
    )
    out += ["", "2. private names used outside their module"]
    for scope, private in metrics["private_names"].items():
        kinds = ", ".join(f"{k} {v}" for k, v in sorted(private["by_kind"].items()))
        out.append(
            f"  {scope}: {private['total']} uses of {private['distinct']} names"
            + (f" ({kinds})" if kinds else "")
        )
        for use in private["occurrences"]:
            out.append(f"    {use['at']}  {use['module']}.{use['name']}  [{use['kind']}]")
    out += ["", "3. imports inside functions"]
    for scope, found in metrics["function_imports"].items():
        out.append(
            f"  {scope}: {found['total']} ({found['own']} of the package's own modules, "
            f"{found['commented']} with a comment, {found['guarded']} in a try that catches "
            "ImportError)"
        )
        for path, counts in found["per_file"].items():
            out.append(
                f"    {path}: {counts['total']} (own {counts['own']}, "
                f"commented {counts['commented']})"
            )
        for o in found["occurrences"]:
            comment = f"  # {o['comment']}" if o["comment"] else ""
            own = ("own " if o["own"] else "") + ("guarded " if o["guarded"] else "")
            out.append(f"      {o['at']} {own}in {o['function']}: {o['statement']}{comment}")
    out += _size_lines(metrics["sizes"])
    out += _walk_lines(metrics["disturbance_walk"])
    return "\n".join(out) + "\n"


def _size_lines(sizes: dict) -> list[str]:
    out = ["", "4. sizes (package)"]
    out.append(
        f"  {sizes['num_modules']} modules, {sizes['total_lines']} lines; median module "
        f"{sizes['median_module_lines']} lines (of {sizes['median_of']} non-empty modules, "
        "re-exporting __init__.py files left out)"
    )
    over = sizes["modules_over_limit"]
    out.append(f"  modules over {MODULE_LINE_LIMIT} lines: {len(over)}")
    out.append("  largest modules:")
    out += [f"    {m['lines']:6d}  {m['file']}" for m in sizes["largest_modules"]]
    counts = ", ".join(f"over {k}: {v}" for k, v in sizes["functions_over"].items())
    out.append(f"  largest functions ({sizes['num_functions']} in all; {counts}):")
    out += [f"    {f['lines']:6d}  {f['name']}  {f['at']}" for f in sizes["largest_functions"]]
    out.append(f"  largest classes ({sizes['num_classes']} in all):")
    out += [f"    {c['lines']:6d}  {c['name']}  {c['at']}" for c in sizes["largest_classes"]]
    return out


def _walk_lines(walk: dict) -> list[str]:
    out = ["", "5. the disturbance box's walk (package, tools, diagrams)"]
    out.append(
        f"  constants {', '.join(walk['constants'])}; attributes "
        f"{', '.join('.' + a for a in walk['attributes'])}; listed apart: reads through self "
        f"(self) and of {', '.join('.' + a for a in walk['listed_attributes'])} (re-read?: "
        "judge by hand, often a signal or symbolic variables)"
    )
    totals = walk["totals"]
    counted = sum(totals[g] for g in ("define", "derive", "re-read"))
    out.append(f"  totals: {counted} counted; " + ", ".join(f"{g} {n}" for g, n in totals.items()))
    for scope, counts in walk["by_scope"].items():
        out.append(f"    {scope}: " + ", ".join(f"{g} {n}" for g, n in counts.items()))
    for group, found in walk["occurrences"].items():
        out.append(f"  {group}: {len(found)}")
        out += [f"    {o['at']}  {o['what']}    | {o['line']}" for o in found]
    return out


def build_parser() -> argparse.ArgumentParser:
    """The command line (standard library only)."""
    parser = cli.argument_parser(__doc__)
    parser.add_argument(
        "--root",
        type=Path,
        default=None,
        help="the source tree measured (default: the repository this script sits in)",
    )
    parser.add_argument(
        "--json", type=Path, default=None, help="also write the report as JSON here (default: no)"
    )
    parser.add_argument("--package", default="drake_funnels", help="the package folder's name")
    parser.add_argument(
        "--constants",
        nargs="+",
        default=["DISTURBANCE_BOUND", "DISTURBANCE_BOX"],
        help="the robot constants whose walk is counted",
    )
    parser.add_argument(
        "--attributes",
        nargs="+",
        default=["disturbance_bound", "disturbance_box"],
        help="attributes whose reads (not through self) count as re-reads of the box",
    )
    parser.add_argument(
        "--listed-attributes",
        nargs="+",
        default=["disturbance"],
        help="attributes whose reads are listed apart as re-read? (they may name a signal or "
        "symbolic variables), not counted",
    )
    return parser


def main(argv: list[str] | None = None) -> dict:
    """Measures the tree (module docstring), prints the report; returns the metrics."""
    args = build_parser().parse_args(argv)
    root = (args.root or Path(__file__).resolve().parents[1]).resolve()
    metrics = measure(
        root,
        args.package,
        tuple(args.constants),
        tuple(args.attributes),
        tuple(args.listed_attributes),
    )
    print(report_text(metrics), end="")
    if args.json is not None:
        args.json.write_text(json.dumps(metrics, indent=1) + "\n")
    return metrics


if __name__ == "__main__":
    main()
