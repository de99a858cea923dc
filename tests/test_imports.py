"""The package's import graph, read from the source (imports inside functions included):
no cycle, and no private name (``_x``) imported from another module. A private module
(``_keys.py``) may be imported from; the names taken from it are public."""

import ast
import os
import subprocess
import sys

import pytest

ROOT = os.path.join(os.path.dirname(__file__), "..", "ehss_jax")


def modules() -> dict[str, str]:
    out = {}
    for dirpath, _, files in os.walk(ROOT):
        for f in files:
            if f.endswith(".py"):
                rel = os.path.relpath(os.path.join(dirpath, f), os.path.dirname(ROOT))[:-3].split(os.sep)
                if rel[-1] == "__init__":
                    rel = rel[:-1]
                out[".".join(rel)] = os.path.join(dirpath, f)
    return out


def imports(name: str, path: str, known: dict) -> list[tuple[str, str, int]]:
    """``(imported module, imported name or '', line)`` of every import in a module."""
    is_pkg = path.endswith("__init__.py")
    tree = ast.parse(open(path).read())
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name.split(".")[0] == "ehss_jax":
                    out.append((a.name, a.name.split(".")[-1], node.lineno))
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".") if is_pkg else name.split(".")[:-1]
                base = base[: len(base) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            if mod.split(".")[0] != "ehss_jax":
                continue
            for a in node.names:
                sub = f"{mod}.{a.name}"
                out.append((sub if sub in known else mod, a.name, node.lineno))
    return out


def test_no_cycle_and_no_private_name_crosses_a_module():
    known = modules()
    assert len(known) > 30
    graph, private = {}, []
    for name, path in known.items():
        edges = set()
        for mod, imported, line in imports(name, path, known):
            if imported.startswith("_") and not imported.startswith("__"):
                private.append(f"{name}:{line} imports {imported} from {mod}")
            if mod != name and mod in known:
                edges.add(mod)
        graph[name] = edges
    assert not private, private

    # Depth-first search for a back edge.
    state, cycles = {}, []

    def visit(n, stack):
        state[n] = 1
        for m in sorted(graph[n]):
            if state.get(m) == 1:
                cycles.append(stack[stack.index(m):] + [m])
            elif m not in state:
                visit(m, stack + [m])
        state[n] = 2

    for n in sorted(graph):
        if n not in state:
            visit(n, [n])
    assert not cycles, cycles


def test_the_checker_sees_a_cycle_and_a_private_import(tmp_path):
    """The walker is not vacuous: it resolves relative imports the way Python does."""
    known = {"ehss_jax.a": "", "ehss_jax.b": "", "ehss_jax.pkg": "", "ehss_jax.pkg._x": ""}
    p = tmp_path / "m.py"
    p.write_text("from .b import _hidden\nfrom .pkg._x import shown\ndef f():\n    from . import a\n")
    got = imports("ehss_jax.a", str(p), known)
    assert ("ehss_jax.b", "_hidden", 1) in got and ("ehss_jax.pkg._x", "shown", 2) in got
    assert ("ehss_jax.a", "a", 4) in got


@pytest.mark.parametrize("argv", [["--help"], ["list"]])
def test_help_and_list_import_no_jax(argv):
    code = ("import sys; from ehss_jax.cli import main\n"
            "try:\n    main(%r)\nexcept SystemExit:\n    pass\n"
            "assert 'jax' not in sys.modules, sorted(m for m in sys.modules if m.startswith('ehss'))\n"
            % argv)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "usage: ehss" in r.stdout or "fig4.2" in r.stdout


def test_the_layout_names_every_module():
    """CONTRIBUTING.md's layout table names each package and each top-level module of ehss_jax,
    and each private module of a package (scenarios/_keys.py ...) in its row."""
    text = open(os.path.join(ROOT, "..", "CONTRIBUTING.md")).read()
    layout = text[text.index("## Layout"):]
    for name, path in modules().items():
        parts = name.split(".")
        if len(parts) == 1:
            continue
        if len(parts) == 2:
            base = parts[1] + ("/" if path.endswith("__init__.py") else ".py")
            assert base in layout, base
        else:
            assert f"`{parts[-1]}`" in layout, name
