"""The package's rooms: imports point one way (simulator <- TorchRL layer <- CVAE <- reproduction), with no cycle
between modules, and ``import mjhumanoid`` costs no torch."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("mjhumanoid", "svae_torchrl")
#: Rooms and what each may import from the project, besides itself (shared = svae_torchrl's top-level modules).
MAY_IMPORT = {
    "mjhumanoid": set(),
    "svae_torchrl.shared": {"mjhumanoid"},
    "svae_torchrl.rl": {"mjhumanoid", "svae_torchrl.shared"},
    "svae_torchrl.cvae": {"mjhumanoid", "svae_torchrl.shared", "svae_torchrl.rl"},
    "svae_torchrl.reproduce": {"mjhumanoid", "svae_torchrl.shared", "svae_torchrl.rl", "svae_torchrl.cvae"},
}


def _modules() -> dict[str, Path]:
    out = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return out


def _imports(name: str, path: Path, known: set[str]) -> set[str]:
    """The project modules ``name`` imports anywhere in its file (function-level imports too): each ``from X import
    y`` is X.y where that is a module, else X."""
    package = name if path.stem == "__init__" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: from the package, level - 1 packages up
                parents = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(parents + ([base] if base else []))
            found.update(f"{base}.{a.name}" if f"{base}.{a.name}" in known else base for a in node.names)
    return {m for m in found if m in known and m != name}


def _graph() -> dict[str, set[str]]:
    modules = _modules()
    return {name: _imports(name, path, set(modules)) for name, path in modules.items()}


def _room(module: str) -> str:
    if module.startswith("mjhumanoid"):
        return "mjhumanoid"
    parts = module.split(".")
    if len(parts) > 1 and f"svae_torchrl.{parts[1]}" in MAY_IMPORT:
        return f"svae_torchrl.{parts[1]}"
    return "svae_torchrl.shared"


def test_no_module_imports_one_that_imports_it_back():
    graph = _graph()
    index, low, stack, on_stack, cycles = {}, {}, [], set(), []

    def visit(v: str) -> None:  # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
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

    for v in graph:
        if v not in index:
            visit(v)
    assert not cycles, cycles


def test_each_room_imports_only_the_rooms_below_it():
    wrong = sorted((a, b) for a, targets in _graph().items() for b in targets
                   if _room(b) != _room(a) and _room(b) not in MAY_IMPORT[_room(a)])
    assert not wrong, wrong


def test_the_cycle_check_can_fail():
    """The checker sees function-level imports: the edge it must catch if the zoo's loader came back into the
    policy module."""
    graph = _graph()
    assert "mjhumanoid.experts.deepmimic_policy" in graph["mjhumanoid.experts.zoo"]  # imported inside load_finetuned
    assert "mjhumanoid.experts.zoo" not in graph["mjhumanoid.experts.deepmimic_policy"]


@pytest.mark.parametrize("code", [
    "import mjhumanoid; mjhumanoid.load('walk').reset()",
    "from mjhumanoid import suite; env = suite.load('humanoid3d', 'jump'); env.reset(); env.step([0.0] * 36); "
    "assert ('humanoid3d', 'walk') in suite.BENCHMARKING",
    "from mjhumanoid.experts import zoo; assert 'walk' in zoo.finetuned_skills()",
])
def test_the_simulator_steps_without_importing_torch(code):
    out = subprocess.run([sys.executable, "-c", f"import sys; {code}; assert 'torch' not in sys.modules, 'torch'"],
                         cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
