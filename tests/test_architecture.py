"""Import boundaries between the folders (an ``ast`` walk over every module).

Each folder has an allow-list: the standard library, the third-party packages
its job needs, and the ``vio`` modules below it. The rules keep ground truth
away from the estimator by construction (the backend cannot import
``vio.datasets``), keep evo out of the product, keep the kernel free of
OpenCV/GTSAM at import time, and keep every optional extra (bags, viewer,
cluster, dense) behind a lazy import. The README's architecture table must
name every module, and no module may grow past the size limit unless the
table says why.
"""

from __future__ import annotations

import ast
import re
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
STDLIB = set(sys.stdlib_module_names) | {"__future__"}

KERNEL = {"vio.types", "vio.errors", "vio.configtools", "vio.fsutil", "vio.warnings", "vio.trajectory", "vio.geometry",
          "vio.stats", "vio.camera", "vio.checks", "vio.health", "vio.exactfloat"}

# Optional extras: never imported at module level anywhere in the product, so the core install works without them.
OPTIONAL = ("rosbags", "mcap", "rerun", "ray", "open3d", "torch", "cupy", "skimage")

# folder -> (its import name, allowed third-party top-level packages, allowed vio prefixes besides its own)
RULES: dict[str, tuple[str, set[str], tuple[str, ...]]] = {
    "datasets": ("vio.datasets", {"numpy", "scipy", "yaml", "cv2", "rosbags", "mcap"}, tuple(KERNEL)),
    "frontend": ("vio.frontend", {"numpy", "scipy", "cv2"}, tuple(KERNEL)),
    "backend": ("vio.backend", {"numpy", "scipy", "gtsam"}, tuple(KERNEL)),
    "eval": ("vio.eval", {"numpy", "scipy", "matplotlib", "pycolmap", "yaml"}, tuple(KERNEL)),
}

# Modules allowed past MAX_LINES, each with its reason (the README's architecture table repeats it).
MAX_LINES = 450
LONG_MODULES: dict[str, str] = {
    "datasets/scene.py": "the synthetic room's exact ray tracer in one place",
    "datasets/synthetic.py": "the whole generator of one sequence, read top to bottom as one recipe",
    "datasets/euroc.py": "the reader of one folder (its stream checks and image files are modules of their own)",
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


def _matches(name: str, prefixes) -> bool:
    return any(name == f or name.startswith(f + ".") for f in prefixes)


def _rel(path: Path) -> str:
    return path.relative_to(ROOT).as_posix() if path.is_relative_to(ROOT) else str(path)


def _violations(path: Path, forbidden: tuple[str, ...], top_level_only: bool = False) -> list[str]:
    return [
        f"{_rel(path)}:{line}: imports {name}"
        for line, name in _imports(path, top_level_only=top_level_only)
        if _matches(name, forbidden)
    ]


def _not_allowed(path: Path, own: str, third_party: set[str], vio_allowed: tuple[str, ...]) -> list[str]:
    bad = []
    for line, name in _imports(path):
        top = name.split(".")[0]
        if top in STDLIB or top in third_party:
            continue
        # ``vio`` itself holds only ``__version__``, so every layer may read it.
        if top == "vio" and (name == "vio" or _matches(name, (own,)) or _matches(name, vio_allowed)):
            continue
        bad.append(f"{_rel(path)}:{line}: imports {name}")
    return bad


@pytest.mark.parametrize("folder", sorted(RULES))
def test_each_folder_imports_only_what_its_allow_list_names(folder: str) -> None:
    own, third_party, vio_allowed = RULES[folder]
    bad = [v for p in sorted((ROOT / folder).rglob("*.py")) for v in _not_allowed(p, own, third_party, vio_allowed)]
    assert not bad, "\n".join(bad)


def test_the_backend_never_sees_the_datasets_so_never_ground_truth() -> None:
    bad = [v for p in sorted((ROOT / "backend").rglob("*.py")) for v in _violations(p, ("vio.datasets", "cv2"))]
    assert not bad, "\n".join(bad)


def test_the_kernel_imports_no_sibling_and_no_heavy_library_at_import_time() -> None:
    allowed = STDLIB | {"numpy", "scipy"}
    bad = []
    for name in sorted(KERNEL):
        path = ROOT / "vio" / f"{name.split('.')[1]}.py"
        if not path.exists():
            continue
        for line, imported in _imports(path, top_level_only=True):
            top = imported.split(".")[0]
            if top in allowed or _matches(imported, tuple(KERNEL)):
                continue
            bad.append(f"{path.relative_to(ROOT)}:{line}: imports {imported}")
    assert not bad, "\n".join(bad)


def test_optional_extras_are_imported_lazily_everywhere() -> None:
    bad = [v for p in _product_modules() for v in _violations(p, OPTIONAL, top_level_only=True)]
    assert not bad, "\n".join(bad)


def test_commands_import_no_other_command() -> None:
    bad = []
    for path in sorted((ROOT / "vio" / "commands").glob("*.py")):
        bad += [f"{path.relative_to(ROOT)}:{line}: imports {name}" for line, name in _imports(path)
                if _matches(name, ("vio.commands",)) and name != "vio.commands"]
    for path in sorted(p for f in ("benchmarks", "vio", "frontend", "backend", "datasets", "eval")
                       for p in (ROOT / f).rglob("*.py") if "commands" not in p.parts):
        bad += _violations(path, ("vio.commands",))
    # vio/cli.py discovers the command modules, which is its job.
    bad = [b for b in bad if not b.startswith("vio/cli.py")]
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
    assert len(_not_allowed(bad_module, "vio.backend", {"gtsam"}, tuple(KERNEL))) == 1


def _readme_architecture() -> str:
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    start = text.index("## Architecture")
    end = text.find("\n## ", start + 1)
    return text[start:end if end > 0 else None]


def test_the_readme_architecture_table_names_every_module() -> None:
    section = _readme_architecture()
    named = set(re.findall(r"`([A-Za-z0-9_/]+\.py)`", section))
    named_basenames = {Path(n).name for n in named} | named
    missing = []
    for path in _product_modules():
        rel = path.relative_to(ROOT).as_posix()
        if path.name == "__init__.py" or path.name == "__main__.py":
            continue
        if rel not in named and path.name not in named_basenames:
            missing.append(rel)
    assert not missing, "modules missing from the README architecture table: " + ", ".join(missing)


def test_no_module_is_longer_than_the_limit_unless_the_readme_says_why() -> None:
    section = _readme_architecture()
    long = []
    for path in _product_modules():
        rel = path.relative_to(ROOT).as_posix()
        n = len(path.read_text(encoding="utf-8").splitlines())
        if n > MAX_LINES and rel not in LONG_MODULES:
            long.append(f"{rel}: {n} lines")
    assert not long, "\n".join(long)
    for rel in LONG_MODULES:
        assert Path(rel).name in section, f"{rel} is allowed past {MAX_LINES} lines but the README does not say why"


def test_no_package_folder_shadows_a_well_known_distribution() -> None:
    import tomllib

    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())
    packages = cfg["tool"]["setuptools"]["packages"]
    assert all(p == "vio" or p.startswith("vio.") for p in packages)
    assert "datasets" not in packages
