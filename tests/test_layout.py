"""The package's layout (DESIGN.md §2): every module imports, no import circle, one front door.

The import graph is read from the source (every ``import`` and ``from … import``, at
module level and inside functions), so a circle is found even where a lazy import would
hide it at run time. A circle is a cycle among modules; a module's own package
``__init__`` counts as the package it re-exports.
"""

from __future__ import annotations

import ast
import importlib
import pkgutil
import subprocess
import sys
from pathlib import Path

import pytest

import idem_yade

PKG = Path(idem_yade.__file__).parent
#: modules that import ``yade`` and so only import inside the yade executable: the YADE
#: host (its front and its private rooms) and the YADE scripts' driver of the run package
YADE_ONLY = {"idem_yade.hosts.yade_host", "idem_yade.hosts._yade_bodies", "idem_yade.hosts._yade_loop",
             "idem_yade.runner.yade_script"}
#: DESIGN.md §2: no module holds more than about 1,000 lines
MAX_LINES = 1000


def _module_name(path):
    rel = path.relative_to(PKG.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _modules():
    return {_module_name(p): p for p in sorted(PKG.rglob("*.py"))}


def _resolve(module, is_package, node, modules):
    """Modules or packages that a ``from``/``import`` node of ``module`` imports.

    ``from P import x`` imports the module ``P.x`` when there is one, else the names of ``P``.
    """
    if isinstance(node, ast.Import):
        return [a.name for a in node.names]
    if node.level == 0:
        base = node.module or ""
    else:
        parts = module.split(".")
        if not is_package:
            parts = parts[:-1]
        parts = parts[: len(parts) - (node.level - 1)]
        base = ".".join(parts + ([node.module] if node.module else []))
    subs = [f"{base}.{a.name}" for a in node.names if f"{base}.{a.name}" in modules]
    return subs + ([base] if len(subs) < len(node.names) else [])


def import_graph():
    """``{module: set of idem_yade modules it imports}``, from the source of every module."""
    mods = _modules()
    graph = {}
    for name, path in mods.items():
        tree = ast.parse(path.read_text(), filename=str(path))
        targets = set()
        for node in ast.walk(tree):
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                for t in _resolve(name, path.name == "__init__.py", node, mods):
                    if t in mods and t != name:
                        targets.add(t)
        graph[name] = targets
    return graph


def find_cycle(graph):
    """One import cycle as a list of modules, or None (iterative depth-first search)."""
    colour = dict.fromkeys(graph, 0)  # 0 new, 1 on the stack, 2 done
    for root in sorted(graph):
        if colour[root]:
            continue
        stack = [(root, iter(sorted(graph[root])))]
        path = [root]
        colour[root] = 1
        while stack:
            node, children = stack[-1]
            for child in children:
                if colour[child] == 1:
                    return path[path.index(child):] + [child]
                if colour[child] == 0:
                    colour[child] = 1
                    path.append(child)
                    stack.append((child, iter(sorted(graph[child]))))
                    break
            else:
                colour[node] = 2
                stack.pop()
                path.pop()
    return None


def test_cycle_finder_finds_a_planted_cycle():
    # the checker itself: a → b → c → a is a cycle, a DAG is not
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b", "c"}, "b": {"c"}, "c": set()}) is None


def test_no_import_circle_in_the_package():
    graph = import_graph()
    assert len(graph) > 25  # the whole package was read
    cycle = find_cycle(graph)
    assert cycle is None, "import circle: " + " → ".join(cycle)


def test_every_module_imports():
    # in a fresh interpreter, so no earlier test's imports help; YADE-only modules are
    # imported inside yade by tests/test_yade_host.py
    names = sorted(n for n in _modules() if n not in YADE_ONLY and not n.endswith("__main__"))
    code = "import importlib, sys\nfor n in sys.argv[1:]:\n    importlib.import_module(n)\nprint('imported', len(sys.argv) - 1)"
    out = subprocess.run([sys.executable, "-c", code, *names], capture_output=True, text=True,
                         cwd=PKG.parent, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == f"imported {len(names)}"


def test_only_the_yade_modules_import_yade():
    for name, path in _modules().items():
        tree = ast.parse(path.read_text())
        uses = any(
            (isinstance(n, ast.Import) and any(a.name.split(".")[0] == "yade" for a in n.names))
            or (isinstance(n, ast.ImportFrom) and n.level == 0 and (n.module or "").split(".")[0] == "yade")
            for n in ast.walk(tree)
        )
        assert uses == (name in YADE_ONLY), name


@pytest.mark.parametrize("name", ["particles", "mechanics", "breakage", "experiments", "hosts", "results", "runner"])
def test_each_stage_states_its_contract_and_exports(name):
    mod = importlib.import_module(f"idem_yade.{name}")
    assert "Contract:" in (mod.__doc__ or "")
    assert mod.__all__ and all(hasattr(mod, n) for n in mod.__all__)


#: the loading programmes (experiments.loading) measure the pack with results' measures
#: (analysis, pack); no other set-up module reaches results
PROGRAMMES = {"idem_yade.experiments.loading"}


def test_stages_depend_only_downstream():
    # DESIGN.md §2: particles depends on no other stage; mechanics and breakage only on
    # particles; experiments never on a host, the run package or (but for the loading
    # programmes' measures) results; results never on a host or the loop
    graph = import_graph()
    allowed = {
        "particles": {"particles"},
        "mechanics": {"particles", "mechanics"},
        "breakage": {"particles", "breakage"},
        "experiments": {"particles", "mechanics", "breakage", "experiments"},
        "results": {"particles", "breakage", "results"},
    }
    for mod, targets in graph.items():
        parts = mod.split(".")
        if len(parts) < 2 or parts[1] not in allowed:
            continue
        for t in targets:
            stage = t.split(".")[1] if t.count(".") else "idem_yade"
            ok = allowed[parts[1]] | ({"results"} if mod in PROGRAMMES else set())
            assert stage in ok, f"{mod} imports {t}"


def test_breakage_never_reaches_up_into_results():
    # the fracture demo lives with the figures (results.fracture_demo) and the CLI
    # (idem-yade demo); no arrow back up from breakage
    graph = import_graph()
    bad = sorted(f"{m} → {t}" for m, ts in graph.items() if m.startswith("idem_yade.breakage")
                 for t in ts if t.startswith("idem_yade.results"))
    assert not bad, bad
    assert not (PKG / "breakage" / "__main__.py").exists()


def test_no_module_exceeds_a_thousand_lines():
    # DESIGN.md §2: a room that grows past about 1,000 lines is two rooms
    long = {name: n for name, path in _modules().items() if (n := len(path.read_text().splitlines())) > MAX_LINES}
    assert not long, long


def test_the_run_package_is_one_room_and_the_programmes_are_experiments():
    # DESIGN.md §2: one run package (Algorithm 1 and the assembly of a run), the loading
    # programmes in experiments, nothing left at the old top-level paths
    mods = _modules()
    assert {"idem_yade.runner", "idem_yade.runner.loop", "idem_yade.runner.assembly",
            "idem_yade.runner.yade_script", "idem_yade.experiments.loading"} <= set(mods)
    assert not {"idem_yade.simulation", "idem_yade.yade_run", "idem_yade.loading"} & set(mods)
    graph = import_graph()
    assert not any(t.startswith(("idem_yade.hosts", "idem_yade.runner")) for m, ts in graph.items()
                   if m.startswith("idem_yade.experiments") for t in ts)
    assert idem_yade.run is idem_yade.runner.run and idem_yade.Simulation is idem_yade.runner.Simulation


def test_top_level_front_door():
    for name in ("ImageParticle", "sphere", "angular_grain", "load_mask", "break_particle", "BreakageConfig",
                 "ThreeParticleSetup", "SingleSphereSetup", "run"):
        assert name in idem_yade.__all__ and hasattr(idem_yade, name)
    with pytest.raises(ValueError, match="engine"):
        idem_yade.run(idem_yade.SingleSphereSetup(), "unused", engine="lammps")


def test_every_module_is_listed_by_pkgutil():
    # the docs build and the import test walk the same modules: no folder lacks an __init__
    walked = {m.name for m in pkgutil.walk_packages(idem_yade.__path__, "idem_yade.")}
    assert set(_modules()) - {"idem_yade"} == walked


def test_every_import_of_the_package_resolves():
    # a lazy import inside a function with a wrong relative path would only fail when
    # that function runs; read every one
    mods = _modules()
    bad = []
    for name, path in mods.items():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.level > 0:
                targets = _resolve(name, path.name == "__init__.py", node, mods)
                if not any(t in mods for t in targets):
                    bad.append(f"{name}: from {'.' * node.level}{node.module or ''} import …")
            if isinstance(node, ast.Import) or (isinstance(node, ast.ImportFrom) and node.level == 0):
                for t in _resolve(name, False, node, mods):
                    if t.startswith("idem_yade.") and t not in mods and t.rsplit(".", 1)[0] not in mods:
                        bad.append(f"{name}: {t}")
    assert not bad, bad


def test_scripts_benchmarks_and_yade_cases_import_real_names():
    # these run outside pytest's process (yade, benchmarks): read their imports of idem_yade
    mods = _modules()
    bad = []
    for folder in ("benchmarks", "yade_scripts", "tests/yade_cases", "tools"):
        for path in sorted((PKG.parent / folder).glob("*.py")):
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, ast.ImportFrom) and node.level == 0 and (node.module or "").startswith("idem_yade"):
                    if node.module not in mods:
                        bad.append(f"{path.name}: {node.module}")
                        continue
                    pkg = importlib.import_module(node.module) if node.module not in YADE_ONLY else None
                    for a in node.names:
                        sub = f"{node.module}.{a.name}"
                        if sub not in mods and pkg is not None and not hasattr(pkg, a.name):
                            bad.append(f"{path.name}: {node.module}.{a.name}")
    assert not bad, bad


def test_demo_entry_points_write_the_figure(tmp_path):
    # the fracture demo moved to results/ (it made fracture and breakage import each
    # other); both ways to call it still write a picture
    from idem_yade import cli

    png = tmp_path / "demo_cli.png"
    assert cli.main(["demo", str(png), "--size", "24"]) == 0
    assert png.stat().st_size > 10_000
    png2 = tmp_path / "demo_m.png"
    out = subprocess.run([sys.executable, "-m", "idem_yade.results.fracture_demo", "--demo", str(png2), "--size", "24"],
                         capture_output=True, text=True, cwd=PKG.parent, timeout=300)
    assert out.returncode == 0, out.stderr
    assert png2.stat().st_size > 10_000
