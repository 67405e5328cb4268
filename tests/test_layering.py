# SPDX-License-Identifier: Apache-2.0
"""Layering of the package, checked on the source with ``ast`` (no import needed): the import graph of
``sqwarp/`` and ``kernels/`` (installed as ``sqwarp.kernels``) has no cycle, the device code imports nothing of
the host code, and only the host modules that launch kernels import ``sqwarp.kernels``. Every import counts,
the lazy ones inside functions too (a lazy cycle is still a circle a reader has to untangle). Also: the one
host quaternion conversion agrees with Warp's ``wp.quat_to_matrix`` (the device one), and the material keys
are listed once."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]

ALLOWED_KERNEL_IMPORTERS = {
    "sqwarp.solver": "runs the step: launches every stage's kernels",
    "sqwarp.pairlist": "builds the pair list with the broad-phase kernels",
    "sqwarp.contact_data": "carries per-pair history over a rebuild (gather kernel); decodes the narrow phase's "
    "info bit layout",
    "sqwarp.geometry": "host geometry queries that launch the narrow-phase kernel (explicit-particle overlaps)",
    "sqwarp.shapes": "support points, evaluated by the device support function",
    "sqwarp.model": "builds the per-particle arrays and classifies their exponents the way the kernels "
    "specialise on them",
    "sqwarp.runner": "energies of the sampled series and of E_p0 (energy kernel)",
    "sqwarp.scene.column": "the deposition's settling criterion (energy kernel)",
    "sqwarp._warp": "Warp's message switches (quiet_warp, warp_messages), kept with the device code so that the "
    "kernels package applies them on import",
}
"""Host modules allowed to import ``sqwarp.kernels``, with the reason."""


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[0] == "kernels":
        parts = ["sqwarp", "kernels", *parts[1:]]
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _modules() -> dict[str, Path]:
    files = sorted((ROOT / "sqwarp").rglob("*.py")) + sorted((ROOT / "kernels").rglob("*.py"))
    return {_module_name(p): p for p in files}


def _imports(name: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """The sqwarp modules ``name`` imports (anywhere in the file), resolved to the modules of ``modules``.
    An import of a package a module lives in (``import sqwarp`` from ``sqwarp.runner``) is left out: Python
    runs a parent package's ``__init__`` before any of its modules anyway, so that edge adds no layering."""
    is_pkg = path.name == "__init__.py"
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".")
                base = base[: len(base) - node.level + (1 if is_pkg else 0)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            found.add(mod)
            found.update(f"{mod}.{a.name}" for a in node.names if f"{mod}.{a.name}" in modules)
    out = set()
    for mod in found:
        while mod and mod not in modules:
            mod = mod.rpartition(".")[0]
        if mod and mod != name and not name.startswith(mod + "."):
            out.add(mod)
    return out


def _graph() -> dict[str, set[str]]:
    modules = _modules()
    return {m: _imports(m, p, modules) for m, p in modules.items()}


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        while work:
            v, it = work[-1]
            for w in it:
                if w not in index:
                    index[w] = low[w] = len(index)
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                    break
                if w in on_stack:
                    low[v] = min(low[v], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    comp = []
                    while True:
                        w = stack.pop()
                        on_stack.discard(w)
                        comp.append(w)
                        if w == v:
                            break
                    if len(comp) > 1:
                        out.append(sorted(comp))
    return out


def test_graph_sees_the_modules():
    g = _graph()
    assert {"sqwarp.config", "sqwarp.solver", "sqwarp.kernels.narrowphase", "sqwarp.scene.column"} <= set(g)
    assert "sqwarp.kernels.broadphase" in g["sqwarp.pairlist"]
    assert "sqwarp.physics" in g["sqwarp.model"]
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_no_import_cycle():
    assert _cycles(_graph()) == []


def test_config_layer_imports_nothing_that_imports_it():
    g = _graph()
    seen, todo = set(), list(g["sqwarp.config"])
    while todo:
        m = todo.pop()
        if m not in seen:
            seen.add(m)
            todo.extend(g[m])
    assert "sqwarp.config" not in seen, sorted(seen)


def test_kernels_import_no_host_module():
    bad = {m: sorted(i for i in deps if not i.startswith("sqwarp.kernels")) for m, deps in _graph().items()}
    assert {m: d for m, d in bad.items() if m.startswith("sqwarp.kernels") and d} == {}


def test_only_launching_host_modules_import_kernels():
    users = {
        m
        for m, deps in _graph().items()
        if not m.startswith("sqwarp.kernels") and any(d.startswith("sqwarp.kernels") for d in deps)
    }
    assert users <= set(ALLOWED_KERNEL_IMPORTERS), sorted(users - set(ALLOWED_KERNEL_IMPORTERS))


def test_every_module_imports_alone():
    """Each module in a fresh interpreter (an import order that only works after another module was loaded
    first would fail here)."""
    names = sorted(m for m in _modules() if m != "sqwarp.render" and m != "sqwarp.vtk_view")
    code = "import importlib, sys\nfor n in sys.argv[1:]:\n    importlib.import_module(n)\n"
    for n in names:
        r = subprocess.run([sys.executable, "-c", code, n], capture_output=True, text=True, cwd=ROOT)
        assert r.returncode == 0, (n, r.stderr[-2000:])


def test_host_rotation_matches_warp_quat_to_matrix():
    """Warp's quaternions are (x, y, z, w) like sqwarp's, and ``wp.quat_to_matrix`` is the same body-to-world
    matrix as :func:`sqwarp.quat.rotation_matrices`, so the kernels use Warp's."""
    import warp as wp

    from sqwarp.quat import rotation_matrices

    q = np.random.default_rng(1).normal(size=(64, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)

    @wp.kernel
    def k(qs: wp.array(dtype=wp.quat), out: wp.array(dtype=wp.mat33)):
        i = wp.tid()
        out[i] = wp.quat_to_matrix(qs[i])

    qs = wp.array(q.astype(np.float32), dtype=wp.quat, device="cpu")
    out = wp.empty(len(q), dtype=wp.mat33, device="cpu")
    wp.launch(k, dim=len(q), inputs=[qs], outputs=[out], device="cpu")
    np.testing.assert_allclose(out.numpy(), rotation_matrices(q), atol=1e-6)


def test_one_host_rotation_formula():
    """The quaternion-to-matrix formula is written once on the host (sqwarp/quat.py)."""
    hits = [
        p.relative_to(ROOT).as_posix()
        for p in sorted((ROOT / "sqwarp").rglob("*.py")) + sorted((ROOT / "bench").glob("*.py"))
        if "1 - 2 * (y * y + z * z)" in p.read_text().replace("1.0 - 2.0", "1 - 2")
    ]
    assert hits == ["sqwarp/quat.py"]


def test_material_keys_listed_once():
    """Every ``[material]`` key is a :class:`~sqwarp.model.Material` field, and ``material_from_config`` passes
    them all (a key added to the schema reaches the model without a second list)."""
    import dataclasses

    from sqwarp.config import SCHEMA, load_config
    from sqwarp.model import Material
    from sqwarp.scene.column import material_from_config

    fields = {f.name for f in dataclasses.fields(Material)}
    assert set(SCHEMA["material"]) <= fields
    cfg = load_config({"run": {"name": "m", "kind": "column"}, "material": {"friction": 0.31, "rolling_friction": 0.1}})
    mat = material_from_config(cfg)
    for k in SCHEMA["material"]:
        assert getattr(mat, k) == cfg.sections["material"][k], k


RUNNER_MAX_LINES = 80
"""Longest function (or method) in sqwarp/runner.py, docstring included."""


def _runner_tree() -> ast.Module:
    path = ROOT / "sqwarp" / "runner.py"
    return ast.parse(path.read_text(), str(path))


def test_runner_functions_are_short():
    """runner.run is split into preparation, a recorder and the loop: each piece reads at once."""
    long = {
        f"{node.name} (line {node.lineno})": node.end_lineno - node.lineno + 1
        for node in ast.walk(_runner_tree())
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef))
        and node.end_lineno - node.lineno + 1 > RUNNER_MAX_LINES
    }
    assert long == {}


def test_runner_uses_no_private_attributes_of_other_objects():
    """runner.py reaches other objects (solver, state, writer) through their public API only: no ``obj._x``
    except on ``self`` (its own classes) and dunder names."""
    bad = [
        f"line {node.lineno}: {ast.unparse(node)}"
        for node in ast.walk(_runner_tree())
        if isinstance(node, ast.Attribute)
        and node.attr.startswith("_")
        and not (node.attr.startswith("__") and node.attr.endswith("__"))
        and not (isinstance(node.value, ast.Name) and node.value.id == "self")
    ]
    assert bad == []


def test_private_attribute_check_sees_violations():
    code = "def f(solver, self):\n    solver._built = True\n    self._ok = 1\n    return solver.__class__\n"
    hits = [
        n.attr
        for n in ast.walk(ast.parse(code))
        if isinstance(n, ast.Attribute)
        and n.attr.startswith("_")
        and not n.attr.startswith("__")
        and not (isinstance(n.value, ast.Name) and n.value.id == "self")
    ]
    assert hits == ["_built"]


if __name__ == "__main__":  # pragma: no cover
    sys.exit(pytest.main([__file__, "-q"]))
