"""The package's layout: old import paths still work for one release (with a
DeprecationWarning) and no module imports another's private names."""

import ast
import importlib
import sys
import warnings
from pathlib import Path

import pytest

import rote

# Old module -> its new home (docs/architecture.md).
ALIASES = {
    "rote._validate": "rote.utils.checks",
    "rote.lockfile": "rote.utils.lockfile",
    "rote.safe_pickle": "rote.utils.safe_pickle",
    "rote.boxes": "rote.geometry.boxes",
    "rote.neighbors": "rote.geometry.neighbors",
    "rote.ppscore": "rote.geometry.ppscore",
    "rote.ops": "rote.geometry.ops",
    "rote.sparse": "rote.geometry.sparse",
    "rote.io": "rote.data.detections",
    "rote.eval.io": "rote.eval.annotations",
    "rote.metrics": "rote.eval.auroc",
    "rote.refine": "rote.method.refine",
    "rote.baselines": "rote.method.baselines",
    "rote.jobs.ppscore": "rote.method.ppscore_job",
    "rote.jobs.authors": "rote.method.authors_format",
    "rote.cli": "rote.apps.cli",
    "rote.demo": "rote.apps.demo",
    "rote.report": "rote.apps.report",
    "rote.diagnose": "rote.apps.diagnose",
    "rote.plots": "rote.apps.plots",
    "rote.example_scene": "rote.sim.example_scene",
    "rote.sim.stats": "rote.sim.counts",
}
# Old modules whose contents went to several new ones: a name each.
SPLIT = {
    "rote.batch": {"run_batch": "rote.utils.parallel", "atomic_write_text": "rote.utils.atomic"},
    "rote.supervision": {"fbs_targets": "rote.method.fbs", "sigmoid_focal_loss": "rote.models.losses"},
    "rote.jobs": {"run_ppscore_job": "rote.method.ppscore_job"},
}


def _fresh_import(name):
    for key in [k for k in sys.modules if k == name]:
        del sys.modules[key]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        module = importlib.import_module(name)
    return module, [w for w in caught if issubclass(w.category, DeprecationWarning)]


@pytest.mark.parametrize("old", sorted(ALIASES))
def test_an_old_path_is_the_new_module_with_a_warning(old):
    new = importlib.import_module(ALIASES[old])
    module, warned = _fresh_import(old)
    assert module is new
    assert any(old in str(w.message) and ALIASES[old] in str(w.message) for w in warned)


@pytest.mark.parametrize("old", sorted(SPLIT))
def test_a_split_module_still_offers_its_names(old):
    module, warned = _fresh_import(old)
    assert warned and old in str(warned[0].message)
    for name, home in SPLIT[old].items():
        assert getattr(module, name) is getattr(importlib.import_module(home), name)


def test_old_attribute_paths_resolve(monkeypatch):
    import rote.eval

    # As in a fresh process: `rote.eval.io` not imported yet.
    monkeypatch.delitem(sys.modules, "rote.eval.io", raising=False)
    monkeypatch.delattr(rote.eval, "io", raising=False)
    with pytest.warns(DeprecationWarning):
        assert rote.eval.io is importlib.import_module("rote.eval.annotations")


def _private_imports(path: Path):
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[0] == "rote":
            for alias in node.names:
                if alias.name.startswith("_") and not alias.name.startswith("__") and alias.name != "_core":
                    yield f"{path.name}:{node.lineno} imports {alias.name} from {node.module}"


def test_no_module_imports_another_modules_private_names():
    package = Path(rote.__file__).parent
    found = [hit for p in sorted(package.rglob("*.py")) for hit in _private_imports(p)]
    assert not found, found


def test_the_private_name_scan_sees_one(tmp_path):
    # The scan above must be able to fail.
    bad = tmp_path / "bad.py"
    bad.write_text("from rote.eval.kitti import _hidden\n")
    assert list(_private_imports(bad)) == ["bad.py:1 imports _hidden from rote.eval.kitti"]


MAX_BODY_LINES = 80


def _long_functions(path: Path, limit: int):
    """Functions whose body, without its docstring, spans more than `limit` lines."""
    for node in ast.walk(ast.parse(path.read_text())):
        if not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            continue
        body = node.body
        if ast.get_docstring(node, clean=False) is not None:
            body = body[1:]
        if body and body[-1].end_lineno - body[0].lineno + 1 > limit:
            yield f"{path.name}:{node.lineno} {node.name}"


def test_no_function_body_is_longer_than_80_lines():
    package = Path(rote.__file__).parent
    found = [hit for p in sorted(package.rglob("*.py")) for hit in _long_functions(p, MAX_BODY_LINES)]
    assert not found, found


def test_the_length_scan_sees_a_long_function(tmp_path):
    long = tmp_path / "long.py"
    long.write_text('def f():\n    """Doc."""\n' + "    x = 1\n" * 81)
    assert list(_long_functions(long, MAX_BODY_LINES)) == ["long.py:1 f"]
    assert not list(_long_functions(long, 81))
