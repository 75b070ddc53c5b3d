"""The packages' import structure: no import cycles, and dependencies point downstream.

Every module of the station's packages is read with ``ast`` and every import counted, those
inside functions included (a cycle hidden in a function is still a cycle). The stages, upstream
first, and what each may import:

    geometry   nothing of ours (a neutral package: meshes, ray-casting)
    capture    geometry; of calibrate only the camera model (CAMERA_MODEL)
    calibrate  capture, geometry
    align      capture, calibrate, geometry
    process    capture, calibrate, align, geometry
    sim        everything but gui
    gui        everything (it presents; nothing imports it)

The camera model (``calibrate.camera``, ``calibrate.calibration``) sits below capture: it imports
nothing of the station but ``capture._io``, whose file helpers import nothing of ours, so that
capture can read calibrations without the two packages importing each other.

``EXCEPTIONS`` lists the few upstream edges allowed, each with its reason; ``KNOWN_CYCLES`` the
cycles another change removes. Both are checked to be still needed, so neither can go stale.
"""
from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("geometry", "capture", "calibrate", "align", "process", "sim", "gui")

ALLOWED = {
    "geometry": set(),
    "capture": {"geometry"},           # and CAMERA_MODEL
    "calibrate": {"capture", "geometry"},
    "align": {"capture", "calibrate", "geometry"},
    "process": {"capture", "calibrate", "align", "geometry"},
    "sim": {"geometry", "capture", "calibrate", "align", "process"},
    "gui": {"geometry", "capture", "calibrate", "align", "process", "sim"},
}
CAMERA_MODEL = {"calibrate.camera", "calibrate.calibration"}
#: What the camera model may import of the station.
CAMERA_MODEL_IMPORTS = CAMERA_MODEL | {"capture._io"}

EXCEPTIONS = {
    ("capture.cli", "sim.replay"): "`station-capture record --rig sim` replays a recorded session through "
                                   "the simulator's rig, the command choosing the backend",
    ("capture.cli", "calibrate.live"): "`station-capture record --check-calibration` runs calibrate's live "
                                       "check on the framesets as they are recorded",
    ("calibrate.tag_check", "align.tags"): "the check's tag reprojection detects tags with align's detector "
                                           "(its options and its safe teardown), not a second copy of it",
    ("calibrate.check", "process.scene"): "`station-calibrate check` reads a session's depth, lenses and poses "
                                          "as `station-process run` does (open_scene)",
}
KNOWN_CYCLES: list[set[str]] = []


def module_graph(root: Path = ROOT) -> dict[str, set[str]]:
    """module → the station modules it imports (anywhere in its body)."""
    files = {}
    for pkg in PACKAGES:
        for f in sorted((root / pkg).rglob("*.py")):
            parts = list(f.relative_to(root).with_suffix("").parts)
            is_pkg = parts[-1] == "__init__"
            files[".".join(parts[:-1] if is_pkg else parts)] = (f, is_pkg)
    graph = {}
    for mod, (f, is_pkg) in files.items():
        deps = set()
        for node in ast.walk(ast.parse(f.read_text(encoding="utf-8"), str(f))):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = mod.split(".") if is_pkg else mod.split(".")[:-1]
                    base = base[:len(base) - (node.level - 1)]
                    prefix = ".".join(base + ([node.module] if node.module else []))
                else:
                    prefix = node.module
                targets = [prefix] + [f"{prefix}.{a.name}" for a in node.names]
            else:
                continue
            for t in targets:
                while t and t not in files:        # a name imported from a module: the module
                    t = t.rpartition(".")[0]
                if t and t != mod:
                    deps.add(t)
        graph[mod] = deps
    return graph


def cycles(graph: dict[str, set[str]]) -> list[set[str]]:
    """The strongly connected components of more than one module (Tarjan, iterative)."""
    index, low, on_stack, stack, out = {}, {}, set(), [], []
    counter = 0
    for start in graph:
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = counter
        counter += 1
        stack.append(start)
        on_stack.add(start)
        while work:
            v, it = work[-1]
            w = next(it, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = counter
                    counter += 1
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph.get(w, ())))))
                elif w in on_stack:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp = set()
                while True:
                    w = stack.pop()
                    on_stack.discard(w)
                    comp.add(w)
                    if w == v:
                        break
                if len(comp) > 1:
                    out.append(comp)
    return out


def upstream_edges(graph: dict[str, set[str]]) -> list[tuple[str, str]]:
    """Imports against the stage order (module docstring), exceptions included."""
    bad = []
    for mod, deps in graph.items():
        pkg = mod.split(".")[0]
        for d in deps:
            dpkg = d.split(".")[0]
            if dpkg == pkg or dpkg in ALLOWED[pkg] or (pkg == "capture" and d in CAMERA_MODEL):
                continue
            bad.append((mod, d))
    return sorted(bad)


GRAPH = module_graph()


def test_the_walk_sees_every_package_and_imports_inside_functions():
    # capture.cli imports calibrate.live only inside a function: the walk must see it
    assert {m.split(".")[0] for m in GRAPH} >= set(PACKAGES) - {"geometry"}
    assert "calibrate.live" in GRAPH["capture.cli"]
    assert "capture.session" in GRAPH["calibrate.rig.command"]


def test_no_import_cycles():
    found = cycles(GRAPH)
    unknown = [sorted(c) for c in found if not any(k <= c for k in KNOWN_CYCLES)]
    assert not unknown, f"import cycles: {unknown}"
    gone = [sorted(k) for k in KNOWN_CYCLES if not any(k <= c for c in found)]
    assert not gone, f"known cycles that no longer exist (remove them from KNOWN_CYCLES): {gone}"


def test_dependencies_point_downstream():
    edges = upstream_edges(GRAPH)
    unexplained = [e for e in edges if e not in EXCEPTIONS]
    assert not unexplained, f"imports against the stage order (tests/test_structure.py): {unexplained}"
    stale = [e for e in EXCEPTIONS if e not in edges]
    assert not stale, f"exceptions no longer needed (remove them from EXCEPTIONS): {stale}"


def test_gui_is_imported_by_no_other_package():
    users = sorted(m for m, deps in GRAPH.items() if not m.startswith("gui")
                   for d in deps if d.split(".")[0] == "gui")
    assert not users, users


def test_the_camera_model_imports_nothing_of_the_station_but_file_helpers():
    for mod in CAMERA_MODEL:
        assert GRAPH[mod] <= CAMERA_MODEL_IMPORTS, (mod, sorted(GRAPH[mod] - CAMERA_MODEL_IMPORTS))
    assert GRAPH["capture._io"] == set()
