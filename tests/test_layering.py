"""The package's layers, written once: data flows one way (docs/architecture.md).

A module may import the modules of its own folder and of the layers below its own, never one
above or beside it, and no modules may import each other in a circle. Every import counts,
also those inside functions: a lazy import is still a dependency. The checks read the source
(``ast``), so they need nothing installed but the package's files.
"""

from __future__ import annotations

import ast
from pathlib import Path

import tomllib

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = ROOT / "gtsam_mig"
FACTORS = ROOT / "factors"  # installed as gtsam_mig.factors

#: Bottom to top. A folder may import its own modules and those of every earlier layer; folders
#: sharing a layer are independent of each other.
LAYERS: list[tuple[str, ...]] = [
    ("plumbing",),              # errors, validation, progress, strict JSON, compiled switch, Dask runner
    ("geodesy",),               # frames through pyproj
    ("sensors",),               # sensor models behind SensorModel, and their files' readers
    ("geometry",),              # observations, rays, tie points, GCPs, DEMs
    ("factors",),               # GTSAM factors, keys and robust losses
    ("estimation",),            # MIG, Hourglass, snooping, accuracy, batch, bundle adjustment
    ("imagery", "landsat"),     # pipelines: real images to adjusted RPCs; Levine's CP filter
    ("io",),                    # every file format in and out, reports, shipped datasets
    ("experiments",),           # the papers' experiments and testbeds
    ("cli",),                   # the gtsam-mig command
]
RANK = {folder: rank for rank, folders in enumerate(LAYERS) for folder in folders}
#: The public face: it may import anything, and nothing inside the package imports it.
FACE = "gtsam_mig"


def module_files() -> dict[str, Path]:
    """Every module of the installed package by its dotted name."""
    files = {}
    for root, prefix in ((PACKAGE, "gtsam_mig"), (FACTORS, "gtsam_mig.factors")):
        for path in sorted(root.rglob("*.py")):
            parts = path.relative_to(root).with_suffix("").parts
            if parts[-1] == "__init__":
                parts = parts[:-1]
            files[".".join((prefix, *parts))] = path
    return files


MODULES = module_files()


def folder_of(module: str) -> str | None:
    """The layer folder of a module (None for the face)."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else None


def resolve(module: str, path: Path, node: ast.ImportFrom | ast.Import) -> list[str]:
    """The package's modules an import statement loads (a name imported from a package is the
    submodule of that name when there is one, else the package itself)."""
    if isinstance(node, ast.Import):
        return [alias.name for alias in node.names if alias.name.split(".")[0] == "gtsam_mig"]
    if node.level:
        base = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
        base = base[: len(base) - (node.level - 1)]
        target = ".".join(base + ([node.module] if node.module else []))
    else:
        target = node.module or ""
    if target.split(".")[0] != "gtsam_mig":
        return []
    found = []
    for alias in node.names:
        child = f"{target}.{alias.name}"
        found.append(child if child in MODULES else target)
    return found


def imports() -> dict[str, set[str]]:
    graph = {}
    for module, path in MODULES.items():
        targets: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                targets.update(t for t in resolve(module, path, node) if t != module)
        graph[module] = targets
    return graph


GRAPH = imports()


def test_every_module_is_in_a_layer():
    stray = [m for m in MODULES if m != FACE and folder_of(m) not in RANK]
    assert not stray, f"modules outside every layer (add them to a folder of LAYERS): {stray}"


def wrong_imports(graph: dict[str, set[str]]) -> list[str]:
    """Every import in `graph` that runs upward or sideways, or names no module of the package."""
    wrong = []
    for module, targets in graph.items():
        if module == FACE:
            continue
        mine = folder_of(module)
        for target in sorted(targets):
            if target not in MODULES:
                wrong.append(f"{module} imports {target}, which does not exist")
                continue
            theirs = folder_of(target)
            if theirs is None:
                wrong.append(f"{module} imports the public face {target}: import the module that defines the name")
            elif theirs != mine and RANK[theirs] >= RANK[mine]:
                side = "beside" if RANK[theirs] == RANK[mine] else "above"
                wrong.append(f"{module} ({mine}) imports {target} ({theirs}, {side} it)")
    return wrong


def circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Tarjan's strongly connected components of `graph` that hold more than one module."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found = []

    def visit(module: str) -> None:
        index[module] = low[module] = len(index)
        stack.append(module)
        on_stack.add(module)
        for target in graph.get(module, ()):
            if target not in graph:
                continue
            if target not in index:
                visit(target)
                low[module] = min(low[module], low[target])
            elif target in on_stack:
                low[module] = min(low[module], index[target])
        if low[module] == index[module]:
            component = []
            while True:
                top = stack.pop()
                on_stack.discard(top)
                component.append(top)
                if top == module:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for module in graph:
        if module not in index:
            visit(module)
    return found


def test_imports_never_run_upward_or_sideways():
    wrong = wrong_imports(GRAPH)
    assert not wrong, "\n".join(wrong)


def test_no_circles():
    found = circles(GRAPH)
    assert not found, f"modules that import each other: {found}"


def test_the_layer_test_sees_a_wrong_import():
    """The checks above are not vacuous: an upward import is seen, and so is a circle."""
    upward = {**GRAPH, "gtsam_mig.plumbing.errors": {"gtsam_mig.geodesy.frames"}}
    assert wrong_imports(upward) == [
        "gtsam_mig.plumbing.errors (plumbing) imports gtsam_mig.geodesy.frames (geodesy, above it)"]
    looped = {**GRAPH, "gtsam_mig.geodesy.frames": GRAPH["gtsam_mig.geodesy.frames"] | {"gtsam_mig.sensors.rpc"}}
    assert any("gtsam_mig.geodesy.frames" in component for component in circles(looped))


def test_every_package_folder_is_installed():
    """pyproject lists its packages by name: a new folder left off the list would be missing
    from the wheel while an editable install still finds it."""
    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    packages = {m for m, p in MODULES.items() if p.name == "__init__.py"}
    assert packages == listed, f"not installed: {sorted(packages - listed)}; listed but absent: {sorted(listed - packages)}"
