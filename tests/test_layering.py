"""Imports run one way: every package of recapa_jax imports only packages ranked below it
(or itself), so there are no cycles between packages; no script under experiments/ or
benchmarks/ imports another script; the metrics package imports no other package but the
rank-0 utilities errors and files (it runs on anyone's logs, with NumPy alone). Imports
under ``if TYPE_CHECKING:`` count too (a type-only import of a module above is still a
circle: config -> variants -> config); relative imports are resolved."""

import ast
import os

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# bottom -> top; a module may import its own package and packages with a smaller rank
RANK = {
    "tracing": 0,
    "compile_cache": 0,
    "errors": 0,
    "files": 0.5,
    "episodes": -1,
    "ot": 0,
    "metrics": 0.75,
    "envs": 0.6,  # uses files (the one atomic writer)
    "models": 1,
    "rollout": 2,
    "host_rollout": 3,
    "losses": 3,
    "baselines": 3,
    "inference": 4,
    "data": 5,
    "summaries": 5,
    "train": 6,
    "probes": 8,
    "calibration": 7,
    "variants": 7,
    "suites": 8,
    "reporting": 9,
    "manifest": 9.5,
    "run_lock": 9.6,
    "config": 10,
    "pipeline": 11,
    "sweep": 12,
    "cli": 12,
}


def _modules(folder):
    for dirpath, _, names in os.walk(os.path.join(ROOT, folder)):
        for n in names:
            if n.endswith(".py"):
                yield os.path.join(dirpath, n)


def _imports(path):
    """Imported module names (anywhere in the file, ``if TYPE_CHECKING:`` blocks included;
    relative imports resolved against the file's package)."""
    tree = ast.parse(open(path).read(), path)
    package = os.path.relpath(os.path.dirname(path), ROOT).split(os.sep)
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = package[: len(package) - node.level + 1] if node.level else []
            module = ".".join(base + ([node.module] if node.module else []))
            out.append(module)
            out += [f"{module}.{a.name}" for a in node.names]
    return out


def _package(path):
    rel = os.path.relpath(path, os.path.join(ROOT, "recapa_jax"))
    return rel.split(os.sep)[0].removesuffix(".py")


def test_every_package_has_a_rank():
    pkgs = {_package(p) for p in _modules("recapa_jax")} - {"__init__"}
    assert pkgs <= set(RANK), sorted(pkgs - set(RANK))


@pytest.mark.parametrize("path", sorted(_modules("recapa_jax")), ids=lambda p: p[len(ROOT) + 1 :])
def test_imports_run_one_way(path):
    mine = _package(path)
    if mine == "__init__":
        return
    bad = []
    for name in _imports(path):
        parts = name.split(".")
        if parts[0] != "recapa_jax" or len(parts) < 2 or parts[1] not in RANK:
            continue
        other = parts[1]
        if other != mine and RANK[other] >= RANK[mine]:
            bad.append(f"{name} (rank {RANK[other]} >= {mine} {RANK[mine]})")
    assert not bad, bad


def test_metrics_imports_no_other_package_and_no_jax():
    # apart from the rank-0 utilities: error lines and the atomic file writer
    allowed = ("recapa_jax.metrics", "recapa_jax.errors", "recapa_jax.files")
    for path in _modules(os.path.join("recapa_jax", "metrics")):
        for name in _imports(path):
            assert not name.startswith("jax"), (path, name)
            if name.startswith("recapa_jax."):
                assert name.startswith(allowed), (path, name)


def test_no_script_imports_another_script():
    for folder in ("experiments", "benchmarks"):
        for path in _modules(folder):
            for name in _imports(path):
                parts = name.split(".")
                if parts[0] == folder and len(parts) > 1 and not parts[1].startswith("_"):
                    raise AssertionError(f"{path} imports {name}")


# modules whose imports all sit at the top (none inside a function); the others still have
# lazy imports to move (issue 28); files.py loads matplotlib (optional for the
# metrics package, which writes through it) only when it saves a figure
TOP_IMPORTS = (
    "config.py",
    "variants.py",
    "cli.py",
    "manifest.py",
    "errors.py",
    "compile_cache.py",
    "calibration.py",
    "host_rollout.py",
    "pipeline.py",
    "probes.py",
    "rollout.py",
    "run_lock.py",
    "summaries.py",
    "sweep.py",
    "reporting/ablations.py",
    "reporting/plots.py",
    "reporting/seeds.py",
    "reporting/tables.py",
    "suites/babyai.py",
    "suites/household.py",
    "suites/regimes.py",
    "train/checkpoint.py",
    "train/config.py",
)


@pytest.mark.parametrize("rel", TOP_IMPORTS)
def test_imports_sit_at_the_module_top(rel):
    path = os.path.join(ROOT, "recapa_jax", rel)
    tree = ast.parse(open(path).read(), path)
    inner = [
        n.lineno
        for f in ast.walk(tree)
        if isinstance(f, ast.FunctionDef | ast.AsyncFunctionDef)
        for n in ast.walk(f)
        if isinstance(n, ast.Import | ast.ImportFrom)
    ]
    assert not inner, f"recapa_jax/{rel}: imports inside functions at lines {inner}"
