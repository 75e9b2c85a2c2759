import ast
import inspect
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


def _stub_params(fn: ast.FunctionDef):
    """(positional names, keyword-only names, names with a default) of a stub."""
    a = fn.args
    pos = [x.arg for x in a.posonlyargs + a.args if x.arg not in ("self", "cls")]
    n_def = len(a.defaults)
    with_default = set(pos[len(pos) - n_def :]) if n_def else set()
    kw = [x.arg for x in a.kwonlyargs]
    with_default |= {x.arg for x, d in zip(a.kwonlyargs, a.kw_defaults) if d is not None}
    return pos, kw, with_default


def _runtime_params(obj):
    sig = inspect.signature(obj)
    pos, kw, with_default = [], [], set()
    for p in sig.parameters.values():
        if p.name in ("self", "cls"):
            continue
        (kw if p.kind is p.KEYWORD_ONLY else pos).append(p.name)
        if p.default is not p.empty:
            with_default.add(p.name)
    return pos, kw, with_default


def _stub_callables():
    for name, node in _stub_names().items():
        runtime = getattr(_native, name)
        if isinstance(node, ast.FunctionDef):
            yield name, node, runtime
        elif isinstance(node, ast.ClassDef) and not issubclass(runtime, BaseException):
            for m in node.body:
                if not isinstance(m, ast.FunctionDef) or any(
                    isinstance(d, ast.Name) and d.id == "property" for d in m.decorator_list
                ):
                    continue
                if m.name == "__init__":
                    yield f"{name}()", m, runtime
                elif not m.name.startswith("__"):
                    yield f"{name}.{m.name}", m, getattr(runtime, m.name)


def test_stub_signatures_match():
    """Parameter names, which are keyword-only and which have defaults agree
    between the stubs and the compiled functions and methods."""
    checked = 0
    for label, node, runtime in _stub_callables():
        assert _stub_params(node) == _runtime_params(runtime), label
        checked += 1
    assert checked >= 10  # not vacuous


def test_stub_properties_are_properties():
    for name, node in _stub_names().items():
        if not isinstance(node, ast.ClassDef):
            continue
        cls = getattr(_native, name)
        for m in node.body:
            if isinstance(m, ast.FunctionDef) and any(
                isinstance(d, ast.Name) and d.id == "property" for d in m.decorator_list
            ):
                assert not callable(getattr(cls, m.name)), f"{name}.{m.name} is a method, the stub says property"
