"""The code's layout: no import circle anywhere in `npdpw` or `sim` (issue 35), the paper's parts
in rooms of their own (`npdpw.models`, `npdpw.search`, `npdpw.pushing`, `npdpw.experiment`,
`npdpw.analysis`), the pushing planners one room each with imports only downward (issue 26), no
module reading another's private names, and each planner of `make_agent` in the one file the
package docstring names."""

from __future__ import annotations

import ast
import pathlib
import sys

import pytest

from npdpw import pushing

ROOT = pathlib.Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "npdpw" / "pushing"
# Lowest first: a room may import only the rooms before it (the package docstring's order).
ORDER = ("presets", "base", "problem", "model_inputs", "npt", "pft", "baselines", "cem", "registry")
# Where each planner name of `make_agent` lives (the registry's docstring says the same).
HOME = {"npt": "npt", "nptroot": "npt", "pft10": "pft", "pft30": "pft", "pft100": "pft", "pft30rs": "pft",
        "oracle": "pft", "centred": "pft", "greedy": "baselines", "random": "baselines", "nptcem": "cem",
        "oraclecem": "cem", "pft30cem": "cem"}


def _imports(path: pathlib.Path) -> list[tuple[str, list[str]]]:
    """(module, names) of every import in a file (names empty for a plain ``import m``)."""
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module:
            out.append((node.module, [a.name for a in node.names]))
        elif isinstance(node, ast.Import):
            out.extend((a.name, []) for a in node.names)
    return out


def _module_name(path: pathlib.Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _import_graph(folders=("npdpw", "sim")) -> dict[str, set[str]]:
    """{module: the modules of ``folders`` it imports}, function-level imports included (a lazy
    import is still an arrow), a package's own submodules left out of its ``__init__``'s arrows
    (handing names on is not a circle)."""
    paths = {_module_name(p): p for f in folders for p in (ROOT / f).rglob("*.py")}
    graph: dict[str, set[str]] = {}
    for name, path in paths.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        targets = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    up = package.split(".")[: len(package.split(".")) - node.level + 1]
                    base = ".".join(up + ([base] if base else []))
                candidates = [f"{base}.{a.name}" for a in node.names] + [base]
            elif isinstance(node, ast.Import):
                candidates = [a.name for a in node.names]
            else:
                continue
            for c in candidates:
                while c and c not in paths:
                    c = c.rpartition(".")[0]
                if c and c != name and not (path.name == "__init__.py" and c.startswith(name + ".")):
                    targets.add(c)
        graph[name] = targets
    return graph


def test_no_import_circle_anywhere():
    graph = _import_graph()
    state: dict[str, int] = {}  # 1 on the path, 2 done

    def visit(m, path):
        state[m] = 1
        for t in sorted(graph[m]):
            if state.get(t) == 1:
                pytest.fail("import circle: " + " -> ".join(path[path.index(t):] + [t]))
            if t not in state:
                visit(t, path + [t])
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m, [m])


def test_the_circle_check_finds_a_circle(tmp_path, monkeypatch):
    """The check above can fail: two modules that import each other inside functions are found."""
    pkg = tmp_path / "npdpw"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("def f():\n    from npdpw.b import g\n")
    (pkg / "b.py").write_text("from npdpw import a\n")
    (tmp_path / "sim").mkdir()
    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path)
    with pytest.raises(pytest.fail.Exception, match="npdpw.a -> npdpw.b -> npdpw.a"):
        test_no_import_circle_anywhere()


def test_the_papers_parts_have_rooms_and_no_loose_modules():
    loose = sorted(p.name for p in (ROOT / "npdpw").glob("*.py") if p.name != "__init__.py")
    assert loose == [], f"modules loose at npdpw's top: {loose}; they belong in a room (npdpw/models, npdpw/analysis, ...)"
    rooms = sorted(p.name for p in (ROOT / "npdpw").iterdir() if (p / "__init__.py").exists())
    assert rooms == ["analysis", "experiment", "models", "pushing", "search"]


def test_every_room_is_in_the_order_and_imports_only_rooms_below_it():
    rooms = sorted(p.stem for p in PACKAGE.glob("*.py") if p.stem != "__init__")
    assert rooms == sorted(ORDER), "a new room of npdpw/pushing must be placed in ORDER (and the package docstring)"
    for i, room in enumerate(ORDER):
        for module, names in _imports(PACKAGE / f"{room}.py"):
            if module == "npdpw" and "pushing" in names:
                pytest.fail(f"pushing/{room}.py imports the package itself")
            if module.startswith("npdpw.pushing"):
                target = module.split(".")[2] if module.count(".") >= 2 else "__init__"
                assert target in ORDER[:i], f"pushing/{room}.py imports {module}, which is not below it"


@pytest.mark.parametrize("folder", ["npdpw", "sim", "benchmarks"])
def test_no_module_imports_another_modules_private_names(folder):
    for path in sorted((ROOT / folder).rglob("*.py")):
        for module, names in _imports(path):
            private = [n for n in names if n.startswith("_") and module != "__future__"]
            assert not private, f"{path.relative_to(ROOT)} imports private {private} from {module}"
        text = path.read_text()
        for alias in ("pushing._", "cem._"):
            assert alias not in text, f"{path.relative_to(ROOT)} reads a private name through {alias!r}"


def test_each_planner_lives_in_one_named_file():
    models = pushing.load_models(ROOT / "checkpoints" / "default")
    from sim.tables import get_table

    table = get_table("strip")
    for name, room in HOME.items():
        agent = pushing.make_agent(name, table, models, budget=0.1)
        assert type(agent).__module__ == f"npdpw.pushing.{room}", name
        assert agent.name == name
    assert set(pushing.PLANNERS) <= set(HOME)


BENCHMARKS = ROOT / "benchmarks"


@pytest.mark.parametrize("script", sorted(p.name for p in BENCHMARKS.glob("*.py")))
def test_every_benchmark_is_cited_and_imports_names_that_exist(script):
    """A study nothing cites is folded or removed (issue 35); a script whose library names moved
    away would only fail when someone runs it, so its imports are checked here."""
    import importlib
    import importlib.util

    pages = [*sorted((ROOT / "docs").glob("*.md")), *sorted((ROOT / "tests").glob("test_*.py"))]
    cited = [p.name for p in pages if p.name != "test_layout.py" and script in p.read_text()]
    assert cited, f"benchmarks/{script} is cited by no docs page or test"
    for module, names in _imports(BENCHMARKS / script):
        if module.split(".")[0] not in ("npdpw", "sim"):
            continue
        mod = importlib.import_module(module)
        for n in names:
            assert hasattr(mod, n) or importlib.util.find_spec(f"{module}.{n}") is not None, (
                f"benchmarks/{script} imports {n} from {module}, which has no such name")
