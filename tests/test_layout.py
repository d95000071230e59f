"""The layout: offrl's modules import each other in layers (no circle, even through imports inside functions,
which would hide one until the function runs), and every script that defines main() calls it."""

import ast
from pathlib import Path

OFFRL = Path(__file__).resolve().parents[1] / "offrl"


def offrl_imports(path: Path) -> set[str]:
    """The offrl modules that a file imports anywhere in it."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module == "offrl":
            found |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith("offrl."):
            found.add(node.module.split(".")[1])
        elif isinstance(node, ast.Import):
            found |= {a.name.split(".")[1] for a in node.names if a.name.startswith("offrl.")}
    return found - {path.stem}


def test_offrl_has_no_import_circle():
    graph = {p.stem: offrl_imports(p) for p in OFFRL.glob("*.py")}
    done, path = set(), []

    def visit(module):
        if module in path:
            raise AssertionError(f"import circle: {' -> '.join(path[path.index(module):] + [module])}")
        if module in done or module not in graph:
            return
        path.append(module)
        for other in sorted(graph[module]):
            visit(other)
        path.pop()
        done.add(module)

    for module in sorted(graph):
        visit(module)
    assert graph["training"] >= {"config", "run_dir", "sweep", "seeds"}  # the walk saw the real imports


def test_every_script_that_defines_main_runs_it():
    # a script whose main() is never called exits 0 having done nothing
    root = OFFRL.parent
    for path in [*root.glob("bench/*.py"), *root.glob("experiments/*.py"), *root.glob("algorithms/*.py"),
                 *OFFRL.glob("*.py")]:
        tree = ast.parse(path.read_text())
        if any(isinstance(node, ast.FunctionDef) and node.name == "main" for node in tree.body):
            guards = [node for node in tree.body if isinstance(node, ast.If) and "__main__" in ast.unparse(node.test)]
            assert guards and "main(" in ast.unparse(guards[-1]), f"{path.relative_to(root)}: main() is never called"
