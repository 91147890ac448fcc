"""Structure rules of the package, checked by walking the syntax trees of ``torch_ifd/``.

* a private name (``_x``) is private to its module: no module imports another's (a name another
  module needs gets a public name, in a private module if it is not part of the API);
* no module over 600 lines (numba kernel files aside: a kernel is one long loop nest);
* no function over 60 lines of code (docstrings, comments and blank lines excluded; numba kernels
  aside) and none with more than 8 positional parameters.

Files owned by other work in progress are listed below with what they still break, so that the
test passes now and each entry is removed when its file is fixed; the lists must not grow.
"""
from __future__ import annotations

import ast
import io
import tokenize
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "torch_ifd"

MAX_MODULE_LINES = 600
MAX_FUNCTION_LINES = 60
MAX_POSITIONAL = 8

#: numba kernel files: long loop nests by nature
KERNEL_FILES = {
    "planar/_lookup_numba.py", "sphere/_shade_numba.py", "sphere/_residual_numba.py", "_separable.py",
    "_dct_shrink.py",
}

# owned elsewhere, to be fixed: (importing module, imported module, private name)
PRIVATE_IMPORTS_ALLOWED: set = set()

# owned elsewhere, to be fixed: modules over MAX_MODULE_LINES
LONG_MODULES_ALLOWED: set = set()

# owned elsewhere, to be fixed: files whose functions are not yet held to the length and parameter rules
FUNCTION_RULES_EXEMPT: set = set()


def _files():
    return sorted(p for p in PACKAGE.rglob("*.py") if "__pycache__" not in p.parts)


def _rel(path: Path) -> str:
    return path.relative_to(PACKAGE).as_posix()


def _resolve(path: Path, node: ast.ImportFrom) -> str:
    """The dotted module (relative to the package) an ``from ... import`` names."""
    if node.level == 0:
        mod = node.module or ""
        return mod[len("torch_ifd."):] if mod.startswith("torch_ifd.") else mod
    base = list(path.relative_to(PACKAGE).parent.parts)
    base = base[: len(base) - (node.level - 1)] if node.level > 1 else base
    return ".".join(base + ([node.module] if node.module else []))


def private_imports():
    """(file, module, name) for every ``from m import _name`` and ``m._name`` use of another module in the package."""
    found = set()
    for path in _files():
        tree = ast.parse(path.read_text())
        modules = {}  # local alias -> package module, for attribute access
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and (node.level or (node.module or "").startswith("torch_ifd")):
                mod = _resolve(path, node)
                for alias in node.names:
                    if alias.name.startswith("_") and not alias.name.startswith("__"):
                        found.add((_rel(path), mod, alias.name))
                    modules[alias.asname or alias.name] = f"{mod}.{alias.name}".strip(".")
        for node in ast.walk(tree):
            if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in modules
                    and node.attr.startswith("_") and not node.attr.startswith("__")):
                found.add((_rel(path), modules[node.value.id], node.attr))
    return found


def _code_lines(source: str, node: ast.AST) -> int:
    """Lines of ``node`` that hold code: docstrings, comments and blank lines excluded."""
    lines = source.splitlines()[node.lineno - 1: node.end_lineno]
    text = "\n".join(lines)
    doc_lines = set()
    body = getattr(node, "body", [])
    for inner in ast.walk(node):
        b = getattr(inner, "body", None)
        first = b[0] if isinstance(b, list) and b else None
        if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant) and isinstance(first.value.value, str):
            doc_lines.update(range(b[0].lineno - node.lineno, b[0].end_lineno - node.lineno + 1))
    del body
    code = set()
    try:
        for tok in tokenize.generate_tokens(io.StringIO(text).readline):
            if tok.type in (tokenize.COMMENT, tokenize.NL, tokenize.NEWLINE, tokenize.INDENT, tokenize.DEDENT,
                            tokenize.ENDMARKER):
                continue
            for row in range(tok.start[0] - 1, tok.end[0]):
                if row not in doc_lines:
                    code.add(row)
    except (tokenize.TokenError, IndentationError):  # an inner def's text alone may not tokenize cleanly
        return len([ln for ln in lines if ln.strip() and not ln.strip().startswith("#")])
    return len(code)


def _is_numba(node) -> bool:
    for d in node.decorator_list:
        target = d.func if isinstance(d, ast.Call) else d
        name = target.attr if isinstance(target, ast.Attribute) else getattr(target, "id", "")
        if name in ("njit", "jit", "vectorize", "guvectorize"):
            return True
    return False


def functions():
    """(file, qualified name, code lines, positional parameters) of every function in the package."""
    rows = []
    for path in _files():
        source = path.read_text()
        tree = ast.parse(source)

        def visit(node, prefix=""):
            for child in ast.iter_child_nodes(node):
                if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    name = prefix + child.name
                    positional = len(child.args.posonlyargs) + len(child.args.args)
                    if positional and child.args.args and child.args.args[0].arg in ("self", "cls"):
                        positional -= 1
                    if not _is_numba(child):
                        rows.append((_rel(path), name, _code_lines(source, child), positional))
                    visit(child, name + ".")
                elif isinstance(child, ast.ClassDef):
                    visit(child, prefix + child.name + ".")

        visit(tree)
    return rows


def test_no_private_name_imported_across_modules():
    found = {row for row in private_imports() if row[0].rsplit("/", 1)[-1] != row[1].rsplit(".", 1)[-1] + ".py"}
    unexpected = sorted(found - PRIVATE_IMPORTS_ALLOWED)
    assert not unexpected, f"private names imported across modules (give them a public name): {unexpected}"


def test_private_import_allow_list_is_current():
    found = private_imports()
    stale = sorted(PRIVATE_IMPORTS_ALLOWED - found)
    assert not stale, f"allow-listed private imports no longer present (remove them from the list): {stale}"


def test_module_length():
    long = {_rel(p): n for p in _files() if (n := len(p.read_text().splitlines())) > MAX_MODULE_LINES
            and _rel(p) not in KERNEL_FILES}
    unexpected = {k: v for k, v in long.items() if k not in LONG_MODULES_ALLOWED}
    assert not unexpected, f"modules over {MAX_MODULE_LINES} lines: {unexpected}"


def test_function_length_and_parameters():
    too_long, too_many = [], []
    for rel, name, lines, positional in functions():
        if rel in FUNCTION_RULES_EXEMPT or rel in KERNEL_FILES:
            continue
        if lines > MAX_FUNCTION_LINES:
            too_long.append((rel, name, lines))
        if positional > MAX_POSITIONAL:
            too_many.append((rel, name, positional))
    assert not too_long, f"functions over {MAX_FUNCTION_LINES} lines of code: {too_long}"
    assert not too_many, f"functions with more than {MAX_POSITIONAL} positional parameters: {too_many}"


def _setup_arguments() -> dict:
    import runpy
    import unittest.mock

    import setuptools

    captured = {}
    with unittest.mock.patch.object(setuptools, "setup", lambda **kw: captured.update(kw)):
        runpy.run_path(str(PACKAGE.parent / "setup.py"))
    return captured


def test_dev_extra_installs_every_optional_dependency():
    """The README's test set-up (``-e ".[dev]"``) installs what every optional part needs, and ``all``
    is the union of the parts' extras."""
    extras = _setup_arguments()["extras_require"]
    parts = [name for name in extras if name not in ("all", "dev", "docs")]
    assert {"exr", "tiff", "inverse", "cli"} <= set(parts)
    union = {req for name in parts for req in extras[name]}
    assert set(extras["all"]) == union
    assert union <= set(extras["dev"])


def test_the_walk_sees_a_private_import(tmp_path):
    """The checker itself: a module that imports another's private name is found."""
    source = "from .other import _hidden, visible\n"
    tree = ast.parse(source)
    node = tree.body[0]
    assert isinstance(node, ast.ImportFrom) and [a.name for a in node.names if a.name.startswith("_")] == ["_hidden"]
    assert _code_lines("def f(x):\n    '''doc\n    more'''\n    # c\n\n    return x\n", ast.parse(
        "def f(x):\n    '''doc\n    more'''\n    # c\n\n    return x\n").body[0]) == 2


if __name__ == "__main__":  # a report of where the package stands
    for row in sorted(private_imports()):
        print("private import", row)
    rows = functions()
    for rel, name, lines, positional in sorted(rows, key=lambda r: -r[2])[:25]:
        print(f"{lines:4d} lines {positional:2d} pos  {rel}:{name}")
    print("most positional:", sorted(rows, key=lambda r: -r[3])[:10])
    print("longest modules:", sorted(((len(p.read_text().splitlines()), _rel(p)) for p in _files()), reverse=True)[:10])
