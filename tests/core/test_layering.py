"""The core's data flow goes one way: every import (module level or inside a
function) from a core folder points to the same or a lower folder, and no core module
imports a scenario plug-in or names one in an importable string."""
from __future__ import annotations

import ast
from pathlib import Path
from typing import Iterator, List, Tuple

PKG_ROOT = Path(__file__).resolve().parents[2] / "corwa_crown"

# bottom first; a module may import from its own layer and the layers before it
LAYERS = ["progress", "report", "spec", "verify", "systems", "nets", "certificate", "train", "reuse", "sim", "certify",
          "benchmark_readme", "benchmark"]
ABOVE_CORE = ["scenarios", "commands", "cli"]


def _module_name(root: Path, path: Path) -> Tuple[str, bool]:
    parts = list(path.relative_to(root.parent).with_suffix("").parts)
    is_pkg = parts[-1] == "__init__"
    return ".".join(parts[:-1] if is_pkg else parts), is_pkg


def imports_of(root: Path, path: Path) -> Iterator[Tuple[int, str]]:
    """(line, absolute module) for every import statement in ``path``, anywhere in the file."""
    mod, is_pkg = _module_name(root, path)
    pkg = mod if is_pkg else mod.rsplit(".", 1)[0]
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg.split(".")[:len(pkg.split(".")) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            for a in node.names:  # "from pkg import submodule" imports pkg.submodule
                yield node.lineno, f"{target}.{a.name}" if not node.module or node.level else target
        elif isinstance(node, ast.Import):
            for a in node.names:
                yield node.lineno, a.name


def _layer(root: Path, module: str):
    parts = module.split(".")
    if parts[0] != root.name or len(parts) < 2:
        return None
    return parts[1]


def _strings(tree: ast.AST) -> Iterator[Tuple[int, str]]:
    doc_ids = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)) and node.body:
            first = node.body[0]
            if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant):
                doc_ids.add(id(first.value))
    for node in ast.walk(tree):
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in doc_ids:
            yield node.lineno, node.value


def violations(root: Path = PKG_ROOT) -> List[str]:
    """Every upward or core-to-scenario import under ``root`` (a package folder)."""
    rank = {name: k for k, name in enumerate(LAYERS)}
    out = []
    for path in sorted(root.rglob("*.py")):
        mod, _ = _module_name(root, path)
        own = _layer(root, mod)
        if own not in rank:
            continue
        rel = path.relative_to(root.parent)
        for line, target in imports_of(root, path):
            other = _layer(root, target)
            if other is None or other == own:
                continue
            if other in ABOVE_CORE:
                out.append(f"{rel}:{line}: core module imports {target} (the core names no scenario / command)")
            elif other in rank and rank[other] > rank[own]:
                out.append(f"{rel}:{line}: {own}/ imports {target} from the higher layer {other}/")
        for line, text in _strings(ast.parse(path.read_text())):
            if f"{root.name}.scenarios" in text:
                out.append(f"{rel}:{line}: core module names a scenario module in a string ({text!r})")
    return out


def test_core_imports_flow_one_way():
    bad = violations()
    assert not bad, "upward imports:\n" + "\n".join(bad)


def test_every_core_folder_is_ranked():
    """A new top-level folder must be placed in LAYERS or ABOVE_CORE, so it cannot dodge the check."""
    tops = {p.name if p.is_dir() else p.stem for p in PKG_ROOT.iterdir()
            if (p.is_dir() and (p / "__init__.py").exists()) or (p.suffix == ".py" and p.stem != "__init__")}
    unranked = tops - set(LAYERS) - set(ABOVE_CORE)
    assert not unranked, f"place {sorted(unranked)} in LAYERS or ABOVE_CORE"


def _fake_package(tmp_path: Path, files: dict) -> Path:
    root = tmp_path / "corwa_crown"
    for rel, text in files.items():
        p = root / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)
    for d in [root] + [p for p in root.rglob("*") if p.is_dir()]:
        (d / "__init__.py").touch()
    return root


def test_the_check_catches_each_kind_of_upward_import(tmp_path):
    """The check is not vacuous: it flags a function-level relative import into a higher
    layer (spec -> certify, as spec/benchmark.py once did), an absolute one (reuse ->
    certify), a sibling-package import (systems -> nets), a core -> scenario import and an
    entry-point string naming a scenario, and accepts downward ones."""
    root = _fake_package(tmp_path, {
        "spec/benchmark.py": "def f():\n    from ..certify import load_certificate\n",
        "reuse/source.py": "def g():\n    import corwa_crown.certify\n",
        "systems/nominal.py": "from ..nets import policy\n",
        "certificate/band.py": "from ..scenarios.band import reuse\n",
        "train/theorem3.py": "X = 'corwa_crown.scenarios.robots.system:robots_factory'\n",
        "certify.py": "from .train import cegis\nfrom .spec import benchmark\n",
        "scenarios/robots/policy.py": "from ...certify import certify\n",
    })
    bad = violations(root)
    for needle in ("spec/benchmark.py:2", "reuse/source.py:2", "systems/nominal.py:1", "certificate/band.py:1",
                   "train/theorem3.py:1"):
        assert any(b.startswith(f"corwa_crown/{needle}") for b in bad), (needle, bad)
    assert not any("certify.py" in b.split(":")[0] and "train" in b for b in bad)
    assert not any("scenarios/robots" in b.split(":")[0] for b in bad)   # plug-ins may import the core
