"""Layering of the import graph. utils/ is the leaf: its modules import the standard library, third-party packages
and each other, never another part of the project (models, metrics, datasets, methods, memory, the scripts,
...). memory/ and methods/ work on memory items and never read datasets/ or the evaluation code."""
import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def project_modules() -> set[str]:
    """Top-level names importable from the repository root: its scripts and its packages."""
    scripts = {p.stem for p in ROOT.glob('*.py')}
    packages = {d.name for d in ROOT.iterdir() if d.is_dir() and not d.name.startswith('.') and any(d.rglob('*.py'))}
    return scripts | packages


def imported_top_levels(path: Path) -> set[str]:
    """Top-level package of every absolute import in the file, function-level imports included."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            names.update(alias.name.split('.')[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0:  # relative imports stay inside utils
            names.add(node.module.split('.')[0])
    return names


def test_project_modules_are_found():
    assert {'utils', 'models', 'metrics', 'datasets', 'methods', 'memory', 'run_ocl'} <= project_modules()


def test_utils_imports_no_other_project_module():
    forbidden = project_modules() - {'utils'}
    offending = {str(p.relative_to(ROOT)): sorted(imported_top_levels(p) & forbidden)
                 for p in sorted((ROOT / 'utils').rglob('*.py'))}
    assert {f: names for f, names in offending.items() if names} == {}


def test_memory_and_methods_import_neither_datasets_nor_evaluation():
    forbidden = {'datasets', 'metrics', 'eval', 'run_ocl', 'train_offline', 'tables', 'plots'}
    offending = {str(p.relative_to(ROOT)): sorted(imported_top_levels(p) & forbidden)
                 for d in ('memory', 'methods') for p in sorted((ROOT / d).rglob('*.py'))}
    assert {f: names for f, names in offending.items() if names} == {}
