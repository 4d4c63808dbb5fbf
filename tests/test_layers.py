"""The layers point one way (../shared/STYLE.md, "Layers"; docs/DESIGN.md draws them).

Three floors: `core` (the contract and the science) imports only itself; `stages` and
`calib` import only `core` (a stage never imports another stage, calib never a stage);
`pipeline` (the command line, run chain, report, scorer, exports) stands on all of them
and nothing in those three imports it. `fixtures` (the independent truth) may use the
floor's formats and math but no stage. The test reads every module's imports with `ast`,
lazy imports inside functions included.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PROJECT = ("core", "stages", "calib", "pipeline", "fixtures", "bench", "tests")

ALLOWED = {
    "core": {"core"},
    "stages": {"core", "stages"},
    "calib": {"core", "calib"},
    "fixtures": {"core", "fixtures"},
    "pipeline": {"core", "stages", "calib", "pipeline"},
}
"""Top-level package -> the project packages its modules may import."""


def module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imports(path: Path, root: Path) -> list[tuple[str, int]]:
    """(imported module, line) for every import in `path`, relative ones resolved."""
    tree = ast.parse(path.read_text(), filename=str(path))
    package = module_name(path, root).split(".")
    if path.name != "__init__.py":
        package = package[:-1]
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(alias.name, node.lineno) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - node.level + 1]
                if node.module:
                    found.append((".".join(base + [node.module]), node.lineno))
                else:
                    found += [(".".join(base + [alias.name]), node.lineno) for alias in node.names]
            else:
                found.append((node.module, node.lineno))
    return found


def violations(root: Path = ROOT) -> list[str]:
    bad = []
    for top, allowed in ALLOWED.items():
        for path in sorted((root / top).rglob("*.py")):
            here = module_name(path, root)
            for target, line in imports(path, root):
                head = target.split(".")[0]
                if head not in PROJECT:
                    continue
                if head not in allowed:
                    bad.append(f"{path.relative_to(root)}:{line}: {here} imports {target} "
                               f"({top} may import only {', '.join(sorted(allowed))})")
                elif top == "stages" and head == "stages":
                    mine, theirs = here.split(".")[:2], target.split(".")[:2]
                    if len(theirs) < 2 or mine[1] != theirs[1]:
                        bad.append(f"{path.relative_to(root)}:{line}: {here} imports {target} "
                                   f"(a stage never imports another stage)")
    return bad


def test_imports_point_down():
    assert violations() == []


def test_the_checker_finds_an_arrow_that_points_up(tmp_path):
    """The checker itself fails on bad input: an upward, a sideways and a relative upward
    import in a small tree."""
    for d in ("core", "stages/gather", "calib", "pipeline", "fixtures"):
        (tmp_path / d).mkdir(parents=True)
        (tmp_path / d / "__init__.py").write_text("")
    (tmp_path / "core" / "files.py").write_text("from pipeline.run import x\nimport numpy\n")
    (tmp_path / "stages" / "pose.py").write_text("def f():\n    from stages.gather import y\n")
    (tmp_path / "stages" / "gather" / "part.py").write_text("from . import other\nfrom core import files\n")
    (tmp_path / "calib" / "photos.py").write_text("from stages import linearize\n")
    (tmp_path / "fixtures" / "rawsim.py").write_text("from core.develop import colour\n")
    found = violations(tmp_path)
    assert len(found) == 3, found
    assert any("core.files imports pipeline.run" in v for v in found)
    assert any("stages.pose imports stages.gather" in v for v in found)
    assert any("calib.photos imports stages" in v for v in found)


@pytest.mark.parametrize("top", sorted(ALLOWED))
def test_every_layer_is_walked(top):
    """A layer with no modules would pass vacuously."""
    assert any((ROOT / top).rglob("*.py"))
