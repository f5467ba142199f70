"""The package's layout follows the data flow: every import, at module level or inside a function,
goes from a stage to itself or to one below it, and no modules import each other in a cycle."""

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "jaxcal"
# Lowest first. training and calibration are siblings: neither imports the other.
STAGES = (
    ("jaxcal.validation", "jaxcal.allocator"),
    ("jaxcal.geometry",),
    ("jaxcal.synthesis",),
    ("jaxcal.scenes",),
    ("jaxcal.data",),
    ("jaxcal.nn",),
    ("jaxcal.training",),
    ("jaxcal.calibration",),
    ("jaxcal.train", "jaxcal.calibrate", "jaxcal.demo"),  # the command lines
)
SIBLINGS = {"jaxcal.training": "jaxcal.calibration", "jaxcal.calibration": "jaxcal.training"}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {_module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def imports_of(module: str) -> set[str]:
    """The jaxcal modules ``module`` imports anywhere in its file (``from P import M`` as ``P.M``
    where ``M`` is a module); the package root's ``__version__`` is not counted."""
    found = set()
    for node in ast.walk(ast.parse(MODULES[module].read_text())):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names if a.name.startswith("jaxcal."))
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            if node.module.split(".")[0] != "jaxcal":
                continue
            for alias in node.names:
                child = f"{node.module}.{alias.name}"
                found.add(child if child in MODULES else node.module)
    return found - {"jaxcal"}


def stage_of(module: str) -> tuple[int, str]:
    for level, prefixes in enumerate(STAGES):
        for prefix in prefixes:
            if module == prefix or module.startswith(prefix + "."):
                return level, prefix
    raise AssertionError(f"{module} belongs to no stage of tests/test_layout.py")


@pytest.mark.parametrize("module", [m for m in MODULES if m != "jaxcal"])
def test_imports_run_down_the_stages(module):
    level, prefix = stage_of(module)
    for imported in imports_of(module):
        other_level, other_prefix = stage_of(imported)
        assert other_level <= level, f"{module} (stage {prefix}) imports {imported} from above"
        assert other_prefix != SIBLINGS.get(prefix), f"{module} imports its sibling {imported}"


def test_no_import_cycles():
    graph = {m: imports_of(m) & set(MODULES) for m in MODULES}
    state = {}

    def visit(module, path):
        state[module] = "open"
        for imported in sorted(graph[module]):
            if state.get(imported) == "open":
                cycle = path[path.index(imported) :] + [imported]
                raise AssertionError("import cycle: " + " -> ".join(cycle))
            if imported not in state:
                visit(imported, [*path, imported])
        state[module] = "done"

    for module in MODULES:
        if module not in state:
            visit(module, [module])


def test_a_stage_violation_is_caught():
    # The rule itself: geometry importing the network would be reported.
    assert stage_of("jaxcal.geometry.camera")[0] < stage_of("jaxcal.nn.models")[0]
    assert stage_of("jaxcal.calibration.video.colmap")[1] == "jaxcal.calibration"
