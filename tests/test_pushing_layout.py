"""The pushing planners' package (issue 26): one room per planner, imports only downward, no
module reading another's private names, and each planner of `make_agent` in the one file the
package docstring names."""

from __future__ import annotations

import ast
import pathlib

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
        for alias in ("pushing._", "shooting._", "cem._"):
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
