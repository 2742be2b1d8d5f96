"""Layers import one way: no module of mrgpd imports (at its head or inside a function) from a
layer above its own. Read from the source with ast, so nothing is imported to check it."""
import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "mrgpd"

# Top to bottom. A module may import from its own layer and the layers below it.
LAYERS = [
    ["cli", "commands", "ros"],
    ["service", "eval", "graspdata"],
    ["pipeline", "results"],
    ["segmentation", "candidates", "descriptors", "scoring", "screening", "sim", "perception", "vis", "vis3d",
     "support_plane"],
    ["types", "geometry", "config", "io", "gripper", "errors", "parallel", "torch_utils", "formats", "progress"],
]
RANK = {name: i for i, layer in enumerate(LAYERS) for name in layer}


def _unit(module: str) -> str:
    """'mrgpd.candidates.generate' -> 'candidates' (a top-level module or subpackage of mrgpd)."""
    return module.split(".")[1]


def _module_name(path: Path) -> str:
    rel = path.relative_to(PACKAGE.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _imports(path: Path) -> list[tuple[int, str]]:
    """(line, absolute module name) of every mrgpd import in the file."""
    name = _module_name(path)
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names if a.name.startswith("mrgpd.")]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[:len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if not target.startswith("mrgpd"):
                continue
            if target == "mrgpd":  # `from mrgpd import io` or `from .. import vis`: the names are modules
                out += [(node.lineno, f"mrgpd.{a.name}") for a in node.names]
            else:
                out.append((node.lineno, target))
    return out


def _files():
    return sorted(p for p in PACKAGE.rglob("*.py") if p.name != "__init__.py" or p.parent != PACKAGE)


def test_every_module_has_a_layer():
    units = {_unit(_module_name(p)) for p in _files()}
    assert units - set(RANK) == set(), "add these modules to LAYERS"


def test_no_import_runs_up_a_layer():
    upward = []
    for path in _files():
        me = _unit(_module_name(path))
        for line, target in _imports(path):
            other = _unit(target)
            if other in RANK and RANK[other] < RANK[me]:
                upward.append(f"{path.relative_to(PACKAGE.parent)}:{line}: {me} imports {target}")
    assert not upward, "imports from a higher layer:\n" + "\n".join(upward)


def test_the_checker_sees_an_upward_import(tmp_path, monkeypatch):
    """The reader resolves relative imports: a stage importing the pipeline is caught."""
    fake = tmp_path / "mrgpd" / "scoring"
    fake.mkdir(parents=True)
    (fake / "bad.py").write_text("def f():\n    from ..pipeline import GraspPipeline\n    from .. import service\n")
    monkeypatch.setitem(globals(), "PACKAGE", tmp_path / "mrgpd")
    targets = [t for _, t in _imports(fake / "bad.py")]
    assert targets == ["mrgpd.pipeline", "mrgpd.service"]
