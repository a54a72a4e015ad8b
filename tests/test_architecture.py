"""The package's architecture: a library below, thin Hydra command-line tools on top."""

from __future__ import annotations

import ast
import importlib
import pkgutil
import subprocess
import sys
from pathlib import Path

import lmc_kornia

PACKAGE = Path(lmc_kornia.__file__).parent
#: the command-line modules: lmc_kornia.cli and the python -m names that forward to it; the only
#: ones that compose Hydra configs
COMMANDS = {"train", "evaluate", "prepare", "hloc_filter"}
CLIS = {"cli", *COMMANDS}
#: the layers, lowest first (docs/architecture.md): a module imports only from lower layers or its
#: own unit; units of one layer do not import each other
LAYERS = [
    {"_version", "checks", "files", "flat", "runtime"},
    {"graph"},
    {"model"},
    {"lmf", "refiner"},
    {"matcher", "adapters"},
    {"twoview"},
    {"data"},
    {"training", "evaluation", "hloc"},
    {"conf"},
    {"cli"},
    COMMANDS,
]
RANK = {unit: i for i, layer in enumerate(LAYERS) for unit in layer}


def _imports(path: Path) -> set[str]:
    """Every module ``path`` imports, at the top or inside a function."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module)
    return out


def _unit(module: str) -> str:
    return module.split(".")[1] if module.count(".") else "<root>"


def _modules():
    for info in pkgutil.walk_packages([str(PACKAGE)], prefix="lmc_kornia."):
        path = PACKAGE.joinpath(*info.name.split(".")[1:])
        path = path / "__init__.py" if info.ispkg else path.with_suffix(".py")
        yield info.name, path


def test_no_library_module_imports_hydra_or_omegaconf():
    offenders = {
        name: sorted(m for m in _imports(path) if m.split(".")[0] in ("hydra", "omegaconf"))
        for name, path in _modules()
        if name.split(".")[1] not in CLIS
    }
    assert not {k: v for k, v in offenders.items() if v}


def test_nothing_imports_a_command_line_module():
    offenders = {
        name: sorted(m for m in _imports(path) if m.startswith("lmc_kornia.") and _unit(m) in CLIS)
        for name, path in _modules()
        if _unit(name) not in CLIS
    }
    assert not {k: v for k, v in offenders.items() if v}


def test_every_unit_has_a_layer_and_imports_only_from_lower_layers():
    units = {_unit(name) for name, _ in _modules()} - {"<root>"}
    assert units <= set(RANK), (
        f"units without a layer (add them to LAYERS and docs/architecture.md): {units - set(RANK)}"
    )
    upward = {}
    for name, path in _modules():
        src = _unit(name)
        if src == "<root>":  # the package root gathers the API: it may import anything but the commands
            continue
        bad = sorted(
            m
            for m in _imports(path)
            if m.startswith("lmc_kornia")
            and _unit(m) != src
            and (m == "lmc_kornia" or RANK[_unit(m)] >= RANK[src])
        )
        if bad:
            upward[name] = bad
    assert not upward, f"imports from the same or a higher layer: {upward}"


def test_no_import_cycle_between_modules():
    names = {name for name, _ in _modules()}
    graph = {
        name: {m for m in _imports(path) if m in names and m != name and not name.startswith(m + ".")}
        for name, path in _modules()
    }
    state: dict[str, int] = {}

    def visit(node: str, stack: list[str]) -> list[str] | None:
        state[node] = 1
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                return [*stack, node, nxt]
            if nxt not in state and (cycle := visit(nxt, [*stack, node])):
                return cycle
        state[node] = 2
        return None

    for name in sorted(graph):
        if name not in state:
            assert (cycle := visit(name, [])) is None, f"import cycle: {' -> '.join(cycle)}"


def test_every_module_imports_and_has_a_docstring():
    for name, _ in _modules():
        mod = importlib.import_module(name)
        assert mod.__doc__ and mod.__doc__.strip(), name


def test_the_readers_of_data_formats_do_not_need_lightning():
    # #28: data/__init__ loaded every DataModule, so hloc.read_cameras and the COLMAP and cache
    # readers imported Lightning
    code = (
        "import sys\n"
        "from lmc_kornia.hloc import read_cameras\n"
        "from lmc_kornia.data.datasets.colmap import read_model\n"
        "from lmc_kornia.data.pipeline.cache import read_cache\n"
        "assert not [m for m in sys.modules if m.split('.')[0] in ('lightning', 'pytorch_lightning')]\n"
        "import lmc_kornia.data as d\n"
        "assert d.PreparedDataModule.__module__ == 'lmc_kornia.data.pipeline.prepared'\n"
        "assert 'sample_pair' in dir(d)\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]


def test_no_module_of_the_package_is_over_400_lines():
    # #28: a module a newcomer can read in one sitting; split it where it grows past this
    long = {
        str(path.relative_to(PACKAGE)): n
        for _, path in _modules()
        if (n := len(path.read_text().splitlines())) > 400
    }
    assert not long, f"modules over 400 lines (split them by what they do): {long}"


def test_prose_is_at_most_a_fifth_of_the_package(tmp_path):
    """Issue #28: docstrings and comments say what and why in a few lines; measurements live in
    docs/ (benchmarks/prose_share.py counts the lines)."""
    import importlib.util

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "prose_share.py"
    spec = importlib.util.spec_from_file_location("prose_share", path)
    assert spec is not None and spec.loader is not None
    prose_share = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(prose_share)
    rows = [prose_share.prose_lines(p) for p in sorted(PACKAGE.rglob("*.py"))]
    prose, total = sum(r[0] for r in rows), sum(r[1] for r in rows)
    share = f"{prose} of {total} non-blank src/ lines are prose ({prose / total:.1%})"
    assert prose / total <= 0.20, share
    # the measure itself: a docstring and a comment line count, code does not
    sample = tmp_path / "sample.py"
    sample.write_text('"""One.\n\nTwo."""\n\n# a comment\nx = 1  # trailing: code\n')
    assert prose_share.prose_lines(sample) == (3, 4)
