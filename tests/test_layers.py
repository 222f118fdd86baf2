"""The package's layers point one way, and no module imports itself back through others.

Layers, lowest first (a module may import its own layer's and lower ones):

0. ``errors``, ``config``, ``seeding``, ``model``, ``lti``, ``reference``, ``rules`` (the compiled rules),
   ``netem_syntax``, ``clikit``, ``ur_models``;
1. the core: ``control``, ``network``, ``plants``;
2. what every runner shares: ``metrics``, ``result``, ``loop``, ``interop``;
3. the runners: ``sim`` (offline) and ``realtime`` (UDP), which never import each other;
3.5 ``testbed``, which runs the real-time nodes in namespaces and compares with offline;
4. what is built on runs: ``experiments``, ``analysis``, ``traces``, ``gym``, ``export``,
   ``wireshark`` (none imports another);
5. ``report`` (it composes experiments and figures);
6. the command line (``cli``, ``__main__`` modules).
"""

from __future__ import annotations

import ast
from collections import defaultdict
from pathlib import Path

import npcs

ROOT = Path(npcs.__file__).resolve().parent
LAYER = {
    **dict.fromkeys(("errors", "config", "seeding", "model", "lti", "reference", "rules", "netem_syntax", "clikit",
                     "ur_models", "data"), 0.0),
    **dict.fromkeys(("control", "network", "plants"), 1.0),
    **dict.fromkeys(("metrics", "result", "loop", "interop", "capture"), 2.0),
    **dict.fromkeys(("sim", "realtime"), 3.0),
    "testbed": 3.5,
    **dict.fromkeys(("experiments", "analysis", "traces", "gym", "export", "wireshark"), 4.0),
    "report": 5.0,
    **dict.fromkeys(("cli", "__main__", "npcs"), 6.0),
}  # fmt: skip


def _modules() -> dict[str, Path]:
    out = {}
    for p in ROOT.rglob("*.py"):
        parts = p.relative_to(ROOT.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = p
    return out


def _graph() -> dict[str, set[str]]:
    mods = _modules()
    graph: dict[str, set[str]] = defaultdict(set)
    for name, path in mods.items():
        pkg = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ImportFrom):
                base = pkg.split(".")
                target = (
                    ".".join([*base[: len(base) - node.level + 1], *([node.module] if node.module else [])])
                    if node.level
                    else node.module or ""
                )
                for c in (target, *(f"{target}.{a.name}" for a in node.names)):
                    if c in mods and c != name:
                        graph[name].add(c)
            elif isinstance(node, ast.Import):
                graph[name].update(a.name for a in node.names if a.name in mods and a.name != name)
    return graph


def _layer(module: str) -> float:
    parts = module.split(".")
    if parts[-1] == "__main__":
        return LAYER["__main__"]
    return LAYER[parts[1] if len(parts) > 1 else "npcs"]


def test_every_module_has_a_layer() -> None:
    missing = sorted(m for m in _modules() if (m.split(".")[1] if "." in m else "npcs") not in LAYER)
    assert missing == []


def test_no_import_points_up_a_layer_or_across_runners() -> None:
    bad = []
    for a, targets in _graph().items():
        for b in targets:
            la, lb = _layer(a), _layer(b)
            same_level_other = la == lb and la in (3.0, 4.0) and a.split(".")[1] != b.split(".")[1]
            if lb > la or same_level_other:
                bad.append(f"{a} -> {b}")
    assert bad == []


def test_no_import_cycles() -> None:
    graph = _graph()
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    cycles: list[list[str]] = []
    counter = [0]

    def visit(v: str) -> None:  # Tarjan's strongly connected components
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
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

    for v in list(_modules()):
        if v not in index:
            visit(v)
    assert cycles == []


def test_the_command_line_module_loads_neither_numpy_nor_pydantic() -> None:
    """npcs.cli sets BLAS's threads and pydantic's plugins in the environment; that works only
    while importing it loads neither library (and keeps ``npcs --help`` quick)."""
    import subprocess
    import sys

    code = (
        "import sys, npcs.cli; print(sorted(m for m in ('numpy', 'pydantic', 'scipy') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
