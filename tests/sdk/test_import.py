"""The runtime's imports: torch-free (importing or using it pulls in no torch, scipy or matplotlib),
no cycle, and the layering of docs/ARCHITECTURE.md."""

import ast
import json
import subprocess
import sys
from pathlib import Path

FORBIDDEN = ("torch", "scipy", "matplotlib")


def _modules_after(code: str) -> set[str]:
    out = subprocess.run(
        [sys.executable, "-c", code + "\nimport sys, json; print(json.dumps(sorted(sys.modules)))"],
        check=True, capture_output=True, text=True,
    ).stdout
    return set(json.loads(out.strip().splitlines()[-1]))


def _top(mods: set[str]) -> set[str]:
    return {m.split(".")[0] for m in mods}


def test_import_pulls_no_heavy_framework():
    top = _top(_modules_after("import transnet_infer"))
    assert not top & set(FORBIDDEN), top & set(FORBIDDEN)
    # opencv and onnxruntime are loaded on first use, not at import.
    assert "onnxruntime" not in top and "cv2" not in top


def test_estimating_pulls_no_heavy_framework():
    code = (
        "import numpy as np\n"
        "from transnet_infer import Estimator\n"
        "est = Estimator()\n"
        "rgb = np.full((48, 64, 3), 120, np.uint8); depth = np.full((48, 64), 0.7, np.float32)\n"
        "mask = np.zeros((48, 64), bool); mask[10:30, 20:40] = True\n"
        "K = np.array([[60.0, 0, 32], [0, 60.0, 24], [0, 0, 1]])\n"
        "r = est.estimate(rgb, depth, K, mask, ['bottle'])\n"
        "assert len(r.instances) == 1\n"
    )
    top = _top(_modules_after(code))
    assert not top & set(FORBIDDEN), top & set(FORBIDDEN)


# ---------------------------------------------------------------- the import graph (docs/ARCHITECTURE.md)

PACKAGE = Path(__file__).resolve().parents[2] / "transnet_infer"
# Each area may import its own modules and those of lower ranks only: cli -> batch -> estimator
# -> pipeline -> geometry/inputs/errors, with io and evaluation beside the pipeline.
RANKS = {
    "errors": 0,
    "categories": 1, "geometry": 1, "inputs": 1,
    "backends": 2, "pipeline": 2, "results": 2, "io": 2,
    "models": 3, "draw": 3, "evaluation": 3,
    "estimator": 4,
    "": 5,  # the package's own __init__: the public names
    "batch": 6,
    "cli": 7,
}


def _module_name(path: Path) -> str:
    parts = ["transnet_infer", *path.relative_to(PACKAGE).with_suffix("").parts]
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _import_time_nodes(tree: ast.Module):
    """The nodes that run when the module is imported: all but the bodies of functions."""
    todo = list(tree.body)
    while todo:
        node = todo.pop()
        yield node
        if not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
            todo.extend(ast.iter_child_nodes(node))


def _import_graph(lazy: bool = True) -> dict[str, set[str]]:
    """transnet_infer module -> the transnet_infer modules it imports (with ``lazy``, in functions too)."""
    modules = {_module_name(p): p for p in PACKAGE.rglob("*.py")}
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
        deps: set[str] = set()
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for node in ast.walk(tree) if lazy else _import_time_nodes(tree):
            if isinstance(node, ast.Import):
                deps |= {a.name for a in node.names}
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                    source = ".".join(base + ([node.module] if node.module else []))
                else:
                    source = node.module or ""
                # "from x import y" imports the module x.y when there is one, else a name of x.
                deps |= {f"{source}.{a.name}" if f"{source}.{a.name}" in modules else source for a in node.names}
        graph[name] = {d for d in deps if d in modules and d != name}
    return graph


def _area(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


def test_every_area_has_a_rank():
    assert {_area(m) for m in _import_graph()} == set(RANKS)


def test_imports_go_one_way():
    wrong = [
        f"{m} imports {d}"
        for m, deps in _import_graph().items()
        for d in deps
        if _area(d) != _area(m) and RANKS[_area(d)] >= RANKS[_area(m)]
    ]
    assert not wrong, "\n".join(wrong)


def test_no_import_cycle():
    # Among the imports that run at import time: a package's factory may import its backend modules
    # lazily, and they the package's shared names.
    graph = _import_graph(lazy=False)
    state: dict[str, int] = {}  # 1: on the current path, 2: done

    def visit(m: str, path: list[str]) -> None:
        state[m] = 1
        for d in sorted(graph[m]):
            if state.get(d) == 1:
                raise AssertionError("import cycle: " + " -> ".join([*path[path.index(d):], d]))
            if d not in state:
                visit(d, [*path, d])
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m, [m])


def test_the_runtime_never_imports_export_or_the_cli_from_below():
    for path in PACKAGE.rglob("*.py"):
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for node in ast.walk(tree):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else (
                [node.module or ""] if isinstance(node, ast.ImportFrom) and not node.level else [])
            assert not any(n == "export" or n.startswith("export.") for n in names), path
    importers = {m for m, deps in _import_graph().items() if any(_area(d) == "cli" for d in deps)}
    assert {_area(m) for m in importers} <= {"cli"}, importers
