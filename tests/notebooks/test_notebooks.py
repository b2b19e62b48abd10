"""The notebooks: stored without outputs, and each runs top to bottom headless.

Execution uses the smallest configuration (``RECAPA_NOTEBOOK_SMALL=1``), a
``python3`` kernelspec pointing at this interpreter (so the kernel sees this
environment), one shared temporary working folder (the notebooks run in order,
so ``02`` reuses the rollout log ``01`` wrote, as in a clone), and the suite's
persistent JAX compilation cache.
"""

import json
import sys
from pathlib import Path

import pytest

from recapa_jax import compile_cache

# one worker runs every test that compiles the tiny main job (pyproject: --dist loadgroup)
pytestmark = pytest.mark.xdist_group("main_job")

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

ROOT = Path(__file__).resolve().parents[2]
NOTEBOOK_DIR = ROOT / "notebooks"
EXPECTED = [
    "01_quickstart.ipynb",
    "02_error_propagation_metrics.ipynb",
    "03_sinkhorn_alignment.ipynb",
]
NOTEBOOKS = [NOTEBOOK_DIR / name for name in EXPECTED]


def test_every_notebook_is_present():
    found = sorted(p.name for p in NOTEBOOK_DIR.glob("*.ipynb"))
    assert found == EXPECTED


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_stored_without_outputs(path):
    nb = nbformat.read(path, as_version=4)
    nbformat.validate(nb)
    assert nb.metadata["kernelspec"]["name"] == "python3"
    for i, cell in enumerate(nb.cells):
        if cell.cell_type == "code":
            assert cell.outputs == [], f"{path.name}: cell {i} has stored outputs"
            assert cell.execution_count is None, f"{path.name}: cell {i} has an execution count"
    first = next(c for c in nb.cells if c.cell_type == "code").source
    for needle in ("REPO_URL", "pip", "jax.devices()", "RECAPA_NOTEBOOK_SMALL"):
        assert needle in first, f"{path.name}: the setup cell lacks {needle!r}"


@pytest.fixture(scope="module")
def notebook_env(tmp_path_factory):
    """Kernelspec for this interpreter, a shared working folder, the kernel's environment."""
    base = tmp_path_factory.mktemp("notebooks")
    spec_dir = base / "jupyter" / "kernels" / "python3"
    spec_dir.mkdir(parents=True)
    spec = {
        "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
        "display_name": "Python 3 (recapa-jax tests)",
        "language": "python",
    }
    (spec_dir / "kernel.json").write_text(json.dumps(spec))
    work = base / "work"
    work.mkdir()
    env = {
        "RECAPA_NOTEBOOK_SMALL": "1",
        "JUPYTER_PATH": str(base / "jupyter"),
        "JUPYTER_PLATFORM_DIRS": "1",
        "IPYTHONDIR": str(base / "ipython"),
        "MPLBACKEND": "module://matplotlib_inline.backend_inline",
        "PYDEVD_DISABLE_FILE_VALIDATION": "1",
        "JAX_COMPILATION_CACHE_DIR": compile_cache.cache_dir() or "",
        "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "1",
    }
    with pytest.MonkeyPatch.context() as mp:
        for k, v in env.items():
            mp.setenv(k, v)
        yield work


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_runs(path, notebook_env):
    nb = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(
        nb,
        timeout=900,
        kernel_name="python3",
        resources={"metadata": {"path": str(notebook_env)}},
    )
    client.execute()  # raises CellExecutionError, with the traceback, on any failing cell
    kinds = [o.get("output_type") for c in nb.cells if c.cell_type == "code" for o in c.outputs]
    assert "error" not in kinds
    assert "display_data" in kinds, f"{path.name}: no figure or table was displayed"
