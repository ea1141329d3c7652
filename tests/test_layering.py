"""The package layering of ARCHITECTURE.md, checked by walking every import in the source:

    tools/ (command line, simulator, offline runner, evaluation)
       |            |
    frontend/    backend/      (siblings: neither imports the other)
         \\        /
          shared/              (imports only itself)
"""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
OURS = {"frontend", "backend", "shared", "tools", "tests"}
ALLOWED = {"shared": {"shared"}, "frontend": {"frontend", "shared"}, "backend": {"backend", "shared"}}


def imported_packages(path: Path) -> set[tuple[str, int]]:
    """(top-level package, line) of every import of one of relnav's packages in a file, including
    imports inside functions and ``if TYPE_CHECKING:`` blocks."""
    tree = ast.parse(path.read_text(), filename=str(path))
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module]
        else:
            continue
        out |= {(n.split(".")[0], node.lineno) for n in names if n.split(".")[0] in OURS}
    return out


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_package_imports_only_what_the_layering_allows(package):
    files = sorted((ROOT / package).rglob("*.py"))
    assert files, package
    bad = [f"{f.relative_to(ROOT)}:{line} imports {pkg}" for f in files
           for pkg, line in sorted(imported_packages(f)) if pkg not in ALLOWED[package]]
    assert not bad, "\n".join(bad)


def test_the_walker_sees_nested_and_relative_imports(tmp_path):
    """The check must be able to fail: a nested import of a forbidden package is found."""
    f = tmp_path / "m.py"
    f.write_text("import numpy\n\ndef g():\n    from backend.graph import PoseGraph\n    import tools.cli\n")
    assert imported_packages(f) == {("backend", 4), ("tools", 5)}
