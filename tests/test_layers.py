"""Layers import one way: no module of mrgpd imports (at its head or inside a function) from a
layer above its own. Read from the source with ast, so nothing is imported to check it."""
import ast
import sys
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "mrgpd"

# Top to bottom. A module may import from its own layer and the layers below it.
LAYERS = [
    ["cli", "commands", "ros"],
    ["service", "eval", "graspdata"],
    ["pipeline", "results"],
    ["segmentation", "candidates", "descriptors", "scoring", "screening", "sim", "perception", "vis", "vis3d",
     "support_plane", "depth_scale"],
    ["types", "geometry", "config", "io", "gripper", "errors", "parallel", "torch_utils", "onnx_files", "onnx_templates",
     "pt_files", "formats", "progress", "colours"],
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


def _package(path: Path) -> str:
    """The package a file's relative imports start from."""
    name = _module_name(path)
    return name if path.name == "__init__.py" else name.rsplit(".", 1)[0]


def _from_target(node: ast.ImportFrom, package: str) -> str:
    """The absolute module a `from ... import` names."""
    if not node.level:
        return node.module or ""
    base = package.split(".")
    base = base[:len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _imports(path: Path) -> list[tuple[int, str]]:
    """(line, absolute module name) of every mrgpd import in the file."""
    package = _package(path)
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names if a.name.startswith("mrgpd.")]
        elif isinstance(node, ast.ImportFrom):
            target = _from_target(node, package)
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


# ---- imports at module heads --------------------------------------------------------------
# A module says at its head what it depends on. An import inside a function is kept only where
# an optional or heavy dependency is the reason, and says so in a `# lazy: ...` comment on its
# line or on the lines just above it. The subcommands are the one exception by design: the
# parser imports every one of them, so each imports its stage modules inside `run` (see
# mrgpd/commands/__init__.py); the standard library, numpy and the CLI's own helpers are never
# the reason there.
COMMANDS_NEVER_LAZY = {"numpy", "yaml", "mrgpd.commands.common", "mrgpd.errors", "mrgpd.config", "mrgpd.progress"}


def _in_function_imports(path: Path) -> list[tuple[int, str]]:
    """(line, module) of every import statement inside a function of the file."""
    package = _package(path)
    out = []
    for fn in ast.walk(ast.parse(path.read_text(), str(path))):
        if not isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
            continue
        for node in ast.walk(fn):
            if isinstance(node, ast.Import):
                out += [(node.lineno, a.name) for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                out.append((node.lineno, _from_target(node, package)))
    return sorted(set(out))


def _says_why(lines: list[str], lineno: int) -> bool:
    """A `# lazy:` comment on the import's line, or above it through imports, comments and `try:`."""
    i = lineno - 1
    while i >= 0:
        text = lines[i]
        if "# lazy:" in text:
            return True
        stripped = text.strip()
        if i < lineno - 1 and not (stripped.startswith(("import ", "from ", "#")) or stripped.startswith("try:")):
            return False
        i -= 1
    return False


def _lazy_imports_without_reason(package: Path) -> list[str]:
    bad = []
    for path in sorted(package.rglob("*.py")):
        lines = path.read_text().splitlines()
        in_commands = path.parent.name == "commands"
        for line, module in _in_function_imports(path):
            top = module.split(".")[0]
            where = f"{path.relative_to(package.parent)}:{line}: {module}"
            if in_commands:
                if top in sys.stdlib_module_names or module in COMMANDS_NEVER_LAZY or top in COMMANDS_NEVER_LAZY:
                    bad.append(where)
            elif not _says_why(lines, line):
                bad.append(where)
    return bad


def test_imports_sit_at_module_heads():
    bad = _lazy_imports_without_reason(PACKAGE)
    assert not bad, "imports inside functions with no `# lazy:` reason (move them to the head):\n" + "\n".join(bad)


def test_the_checker_sees_an_import_in_a_function(tmp_path, monkeypatch):
    pkg = tmp_path / "mrgpd"
    monkeypatch.setitem(globals(), "PACKAGE", pkg)
    (pkg / "commands").mkdir(parents=True)
    (pkg / "stage.py").write_text("def f():\n    import json\n\n\ndef g():\n    import torch  # lazy: 4 s\n\n\n"
                                  "def h():\n    try:  # lazy: optional\n        import ray\n    except ImportError:\n"
                                  "        pass\n")
    (pkg / "commands" / "cmd.py").write_text("def run():\n    import json\n    from ..pipeline import GraspPipeline\n"
                                             "    from .common import write_json\n")
    bad = _lazy_imports_without_reason(pkg)
    assert bad == ["mrgpd/commands/cmd.py:2: json", "mrgpd/commands/cmd.py:4: mrgpd.commands.common",
                   "mrgpd/stage.py:2: json"]
