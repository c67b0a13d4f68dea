"""Import boundaries between the folders (an ``ast`` walk over every module).

The rules keep ground truth away from the estimator by construction (the
backend cannot import ``vio.datasets``), keep evo out of the product, and keep
the kernel free of OpenCV/GTSAM at import time.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

KERNEL = {"vio.types", "vio.errors", "vio.configtools", "vio.fsutil", "vio.warnings", "vio.trajectory", "vio.geometry", "vio.stats"}

# package -> (folder, forbidden import prefixes)
RULES: dict[str, tuple[str, tuple[str, ...]]] = {
    "vio.datasets": ("datasets", ("vio.frontend", "vio.backend", "vio.eval", "vio.pipeline", "vio.cli", "gtsam")),
    "vio.frontend": ("frontend", ("gtsam", "vio.datasets", "vio.backend", "vio.eval", "vio.pipeline", "vio.cli")),
    "vio.backend": ("backend", ("cv2", "vio.datasets", "vio.frontend", "vio.eval", "vio.pipeline", "vio.cli")),
    "vio.eval": ("eval", ("vio.frontend", "vio.backend", "vio.datasets", "vio.pipeline", "vio.cli", "gtsam", "cv2")),
}


def _imports(path: Path, *, top_level_only: bool = False) -> list[tuple[int, str]]:
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    nodes = tree.body if top_level_only else list(ast.walk(tree))
    found: list[tuple[int, str]] = []
    for node in nodes:
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.append((node.lineno, node.module))
    return found


def _product_modules() -> list[Path]:
    folders = ["vio", "frontend", "backend", "datasets", "eval"]
    return sorted(p for f in folders for p in (ROOT / f).rglob("*.py"))


def _violations(path: Path, forbidden: tuple[str, ...], top_level_only: bool = False) -> list[str]:
    return [
        f"{path.relative_to(ROOT)}:{line}: imports {name}"
        for line, name in _imports(path, top_level_only=top_level_only)
        if any(name == f or name.startswith(f + ".") for f in forbidden)
    ]


@pytest.mark.parametrize("package", sorted(RULES))
def test_each_folder_imports_only_what_its_layer_allows(package: str) -> None:
    folder, forbidden = RULES[package]
    bad = [v for p in sorted((ROOT / folder).rglob("*.py")) for v in _violations(p, forbidden)]
    assert not bad, "\n".join(bad)


def test_the_kernel_imports_no_sibling_and_no_heavy_library_at_import_time() -> None:
    forbidden = ("cv2", "gtsam", "gtsam_unstable", "matplotlib", "pycolmap", "vio.datasets", "vio.frontend",
                 "vio.backend", "vio.eval", "vio.pipeline", "vio.cli")
    bad = []
    for name in sorted(KERNEL):
        path = ROOT / "vio" / f"{name.split('.')[1]}.py"
        if path.exists():
            bad += _violations(path, forbidden, top_level_only=True)
    assert not bad, "\n".join(bad)


def test_the_product_never_imports_evo() -> None:
    bad = [v for p in _product_modules() for v in _violations(p, ("evo",))]
    assert not bad, "\n".join(bad)


def test_the_rule_checker_sees_a_forbidden_import(tmp_path: Path) -> None:
    bad_module = tmp_path / "bad.py"
    bad_module.write_text("import os\nfrom vio.datasets.euroc import open_euroc\n\ndef f():\n    import gtsam\n")
    found = [name for _, name in _imports(bad_module)]
    assert "vio.datasets.euroc" in found and "gtsam" in found
    assert [name for _, name in _imports(bad_module, top_level_only=True)] == ["os", "vio.datasets.euroc"]


def test_no_package_folder_shadows_a_well_known_distribution() -> None:
    import tomllib

    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())
    packages = cfg["tool"]["setuptools"]["packages"]
    assert all(p == "vio" or p.startswith("vio.") for p in packages)
    assert "datasets" not in packages
