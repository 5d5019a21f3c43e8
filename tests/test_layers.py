"""The package's layers point one way: every import goes down, never up, across or round a cycle.

    sensor -> text -> objects -> data, models, envs -> train -> eval -> policy -> scripts

(``io_utils``, ``cli`` and ``shapes`` sit under everything.) Scripts (``experiments``, ``data_tools``,
``benchmarks``) may import the package and their own helper modules, never another script.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGE = "fgcltp_jax"
RANKS = {
    "io_utils": 0, "cli": 0, "shapes": 0,
    "sensor": 1,
    "text": 2,
    "objects": 3,
    "data": 4, "models": 4, "envs": 4,
    "train": 5,
    "eval": 6,
    "policy": 7,
}
SCRIPT_FOLDERS = ("experiments", "data_tools", "benchmarks")


def _module_name(path: Path) -> str:
    parts = path.relative_to(REPO).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path) -> list[tuple[int, str]]:
    """(line, imported module) for every import in the file, function-local ones included."""
    tree = ast.parse(path.read_text(), filename=str(path))
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.append((node.lineno, node.module))
            # ``from pkg import module`` imports the module too.
            found += [(node.lineno, f"{node.module}.{alias.name}") for alias in node.names]
    return found


def _files(folder: str) -> list[Path]:
    return sorted((REPO / folder).rglob("*.py"))


def _known_modules() -> set[str]:
    return {_module_name(p) for folder in (PACKAGE, *SCRIPT_FOLDERS) for p in _files(folder)}


def _layer(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if parts[0] == PACKAGE and len(parts) > 1 else None


def _is_script(module: str) -> bool:
    path = REPO / (module.replace(".", "/") + ".py")
    return path.is_file() and "__name__ == \"__main__\"" in path.read_text()


def layer_violations() -> list[str]:
    known = _known_modules()
    bad = []
    for folder in (PACKAGE, *SCRIPT_FOLDERS):
        for path in _files(folder):
            me = _module_name(path)
            for line, target in _imports(path):
                if target not in known:
                    continue
                where = f"{path.relative_to(REPO)}:{line} imports {target}"
                if folder == PACKAGE:
                    mine, theirs = _layer(me), _layer(target)
                    if target.split(".")[0] != PACKAGE:
                        bad.append(f"{where}: the package imports a script")
                    elif mine is None or theirs is None or mine == theirs:
                        continue
                    elif mine not in RANKS or theirs not in RANKS:
                        bad.append(f"{where}: {mine if mine not in RANKS else theirs} has no layer in tests/test_layers.py")
                    elif RANKS[theirs] >= RANKS[mine]:
                        way = "across" if RANKS[theirs] == RANKS[mine] else "up"
                        bad.append(f"{where}: {mine} -> {theirs} points {way}")
                elif target.split(".")[0] in SCRIPT_FOLDERS and target != me and _is_script(target):
                    bad.append(f"{where}: a script imports another script")
    return bad


def import_cycles() -> list[str]:
    """Cycles among the package's modules (each reported once, as its members in order)."""
    known = {m for m in _known_modules() if m.startswith(PACKAGE)}
    graph = {_module_name(p): {t for _, t in _imports(p) if t in known and t != _module_name(p)} for p in _files(PACKAGE)}
    cycles, state = set(), {}

    def visit(node, stack):
        state[node] = "open"
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if nxt.startswith(node + "."):  # a package importing its own submodule is no cycle
                continue
            if state.get(nxt) == "open":
                loop = stack[stack.index(nxt):]
                if not any(a.startswith(b + ".") or b.startswith(a + ".") for a, b in zip(loop, loop[1:] + loop[:1])):
                    i = loop.index(min(loop))
                    cycles.add(" -> ".join(loop[i:] + loop[:i] + [loop[i]]))
            elif nxt not in state:
                visit(nxt, stack)
        stack.pop()
        state[node] = "done"

    for node in sorted(graph):
        if node not in state:
            visit(node, [])
    return sorted(cycles)


def test_every_import_points_down():
    bad = layer_violations()
    assert not bad, "imports against the layers:\n" + "\n".join(bad)


def test_no_import_cycles():
    cycles = import_cycles()
    assert not cycles, "import cycles:\n" + "\n".join(cycles)


def test_every_layer_is_ranked():
    folders = {p.name for p in (REPO / PACKAGE).iterdir() if p.is_dir() and (p / "__init__.py").exists()}
    modules = {p.stem for p in (REPO / PACKAGE).glob("*.py") if p.stem != "__init__"}
    assert folders | modules <= set(RANKS), f"unranked: {sorted((folders | modules) - set(RANKS))}"


@pytest.mark.parametrize("source, target, expected", [
    ("data", "models", "across"), ("sensor", "data", "up"), ("train", "eval", "up"),
])
def test_the_check_names_a_bad_import(tmp_path, monkeypatch, source, target, expected):
    # The checker itself: a planted import in a copy of one module is reported with its line.
    victim = next(p for p in _files(f"{PACKAGE}/{source}") if p.name != "__init__.py")
    planted = victim.read_text() + f"\n\nfrom {PACKAGE}.{target} import __name__ as _planted\n"
    text = {victim: planted}
    real_read = Path.read_text
    monkeypatch.setattr(Path, "read_text", lambda self, *a, **k: text.get(self) or real_read(self, *a, **k))
    bad = layer_violations()
    assert any(str(victim.relative_to(REPO)) in b and f"points {expected}" in b for b in bad), bad
