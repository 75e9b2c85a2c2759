import ast
from pathlib import Path

import piezo_smc
from piezo_smc import _native


def _stub_names():
    tree = ast.parse((Path(piezo_smc.__file__).parent / "_native.pyi").read_text())
    names = {}
    for node in tree.body:
        if isinstance(node, (ast.FunctionDef, ast.ClassDef)):
            names[node.name] = node
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            names[node.target.id] = node
        elif isinstance(node, ast.Assign):
            for t in node.targets:
                if isinstance(t, ast.Name):
                    names[t.id] = node
    return {k: v for k, v in names.items() if not k.startswith("_") or k == "__version__"}


def _runtime_names():
    return {n for n in dir(_native) if not n.startswith("_") or n == "__version__"}


def test_stub_names_match_module():
    assert set(_stub_names()) == _runtime_names()


def test_stub_class_members_match():
    stubs = _stub_names()
    for name, node in stubs.items():
        if not isinstance(node, ast.ClassDef) or issubclass(getattr(_native, name), BaseException):
            continue
        stub_members = {n.name for n in node.body if isinstance(n, ast.FunctionDef) and not n.name.startswith("_")}
        runtime = {m for m in dir(getattr(_native, name)) if not m.startswith("_")}
        assert stub_members == runtime, name


def test_package_reexports_everything():
    # every native name, plus the Python-level API (tuning)
    assert _runtime_names() <= set(piezo_smc.__all__)
    assert all(hasattr(piezo_smc, n) for n in piezo_smc.__all__)
    assert (Path(piezo_smc.__file__).parent / "py.typed").exists()
