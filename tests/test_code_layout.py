"""The code's layout, read with ``ast``: no import circle anywhere in the repository, no project
import hidden in a function without a reason written beside it, no module in ``daif_mav/`` over
500 lines and no class over 300."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "daif_mav"
MAX_MODULE_LINES = 500
MAX_CLASS_LINES = 300
#: the files the compiled-core engineer owns: being compiled in issue 25; split there
COMPILED_IN_ISSUE_25 = {"core/autopilot.py", "core/daif_plus.py", "core/controllers.py", "core/predictor.py",
                        "core/models.py"}
#: a project import inside a function carries this comment on its line (or the line above),
#: saying why it is there: an optional dependency, or a subcommand's start-up cost
LAZY_MARKER = "# lazy:"
#: where a function-level project import needs that reason (tests may import where they test)
LAZY_CHECKED = ("daif_mav", "sim", "tools", "benchmarks")
SKIP_DIRS = {".git", "__pycache__", "build", "dist", ".venv", "venv", "node_modules"}


def _sources() -> list[Path]:
    return sorted(p for p in ROOT.rglob("*.py")
                  if not SKIP_DIRS.intersection(p.relative_to(ROOT).parts) and not p.name.startswith("."))


def _module_name(path: Path) -> str:
    """Dotted name of a file as it is imported (the repo's sim/ ships as daif_mav.sim)."""
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[0] == "sim":
        parts.insert(0, "daif_mav")
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _says_why(lines: list[str], node) -> bool:
    """The import's lines, or the run of imports and comments right above it, carry the marker."""
    if any(LAZY_MARKER in line for line in lines[node.lineno - 1:node.end_lineno]):
        return True
    k = node.lineno - 2
    while k >= 0 and lines[k].strip().startswith(("from ", "import ", "#")):
        if LAZY_MARKER in lines[k]:
            return True
        k -= 1
    return False


class _Graph:
    """Every project module and the project modules each imports (module and function level)."""

    def __init__(self):
        self.files = {_module_name(p): p for p in _sources()}
        self.edges: dict[str, set[str]] = {}
        self.inner: list[tuple[str, int, str]] = []  # (file, line, imported) of function-level imports
        for name, path in self.files.items():
            text = path.read_text()
            lines = text.splitlines()
            self.edges[name] = set()
            for node in ast.walk(ast.parse(text)):
                if not isinstance(node, (ast.Import, ast.ImportFrom)):
                    continue
                targets = self._resolve(name, path, node)
                self.edges[name].update(targets)
                if targets and node.col_offset > 0 and not _says_why(lines, node):
                    self.inner.append((str(path.relative_to(ROOT)), node.lineno, sorted(targets)[0]))

    def _resolve(self, name: str, path: Path, node) -> set[str]:
        if isinstance(node, ast.Import):
            wanted = [a.name for a in node.names]
        else:
            base = node.module or ""
            if node.level:
                pkg = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
                pkg = pkg[:len(pkg) - (node.level - 1)]
                base = ".".join(pkg + ([node.module] if node.module else []))
            # `from pkg import sub` imports the submodule; `from mod import name`, the module
            wanted = [f"{base}.{a.name}" if f"{base}.{a.name}" in self.files else base for a in node.names]
        here = name.rpartition(".")[0]
        out = set()
        for w in wanted:
            sibling = f"{here}.{w}" if here else w  # a script's sibling (sys.path is its folder)
            for candidate in ((sibling,) if not here.startswith("daif_mav") else ()) + (w,):
                if candidate in self.files and candidate != name:
                    out.add(candidate)
                    break
        return out

    def cycles(self) -> list[list[str]]:
        """The strongly connected components of more than one module (Tarjan, iterative)."""
        index, low, on, stack, out, counter = {}, {}, set(), [], [], [0]
        for root in self.edges:
            if root in index:
                continue
            work = [(root, iter(sorted(self.edges[root])))]
            index[root] = low[root] = counter[0]
            counter[0] += 1
            stack.append(root)
            on.add(root)
            while work:
                v, it = work[-1]
                w = next(it, None)
                if w is not None:
                    if w not in index:
                        index[w] = low[w] = counter[0]
                        counter[0] += 1
                        stack.append(w)
                        on.add(w)
                        work.append((w, iter(sorted(self.edges[w]))))
                    elif w in on:
                        low[v] = min(low[v], index[w])
                    continue
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    comp = []
                    while True:
                        x = stack.pop()
                        on.discard(x)
                        comp.append(x)
                        if x == v:
                            break
                    if len(comp) > 1:
                        out.append(sorted(comp))
        return out


@pytest.fixture(scope="module")
def graph() -> _Graph:
    return _Graph()


def test_the_graph_sees_the_project(graph):
    """The walk finds the package, the emulator, the tools and the tests, and their imports."""
    assert {"daif_mav.companion.daemon", "daif_mav.sim.emulator.emulator", "tests.test_code_layout"} <= set(graph.files)
    assert "daif_mav.companion.vehicle" in graph.edges["daif_mav.companion.daemon"]
    assert "daif_mav.errors" in graph.edges["daif_mav.cli"]


def test_no_import_circle_anywhere(graph):
    assert graph.cycles() == []


def test_a_circle_is_found():
    """The check itself: two modules importing each other (one inside a function) are a circle."""
    g = _Graph.__new__(_Graph)
    g.edges = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert g.cycles() == [["a", "b", "c"]]


def test_function_level_project_imports_say_why(graph):
    """A project import inside a function is there for an optional dependency or a
    subcommand's start-up cost, and says so (``# lazy: ...``)."""
    unexplained = [(f, line, what) for f, line, what in graph.inner
                   if f.split("/")[0] in LAZY_CHECKED and f.removeprefix("daif_mav/") not in COMPILED_IN_ISSUE_25]
    assert unexplained == []


def _package_files():
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PACKAGE).as_posix()
        if rel not in COMPILED_IN_ISSUE_25:
            yield rel, path


def test_no_module_over_500_lines():
    long = {rel: n for rel, path in _package_files() if (n := len(path.read_text().splitlines())) > MAX_MODULE_LINES}
    assert long == {}


def test_no_class_over_300_lines():
    long = {}
    for rel, path in _package_files():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ClassDef) and (n := node.end_lineno - node.lineno + 1) > MAX_CLASS_LINES:
                long[f"{rel}:{node.name}"] = n
    assert long == {}


def test_the_exempt_files_exist():
    """The exemption names files that are there (a moved file must leave the list)."""
    assert all((PACKAGE / rel).is_file() for rel in COMPILED_IN_ISSUE_25)


def test_every_module_says_what_it_owns():
    """Each module of the package opens with a docstring (the companion's parts: what they own)."""
    missing = [rel for rel, path in _package_files() if not ast.get_docstring(ast.parse(path.read_text()))
               and path.name != "__main__.py"]
    assert missing == []
    for name in ("commands", "control", "daemon", "fence_guard", "offboard", "report", "sequence", "supervisor",
                 "telemetry", "ticker", "vehicle"):
        doc = ast.get_docstring(ast.parse((PACKAGE / "companion" / f"{name}.py").read_text()))
        assert len(doc) > 150 and "own" in doc, name  # says what it owns
