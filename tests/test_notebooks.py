"""Every notebook in ``notebooks/`` runs top to bottom (nbclient, kernel ``python3``).

The notebooks are executed in a temporary working directory with the Agg backend. The
``python3`` kernel is checked to run this interpreter (jupyter_client replaces a kernelspec's
``python`` by ``sys.executable``); if it does not, the code cells are executed in-process in a
fresh namespace instead, so a foreign kernel can never make the test pass or fail.
"""

from __future__ import annotations

import os
import sys
import warnings
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))
EXPECTED = {
    "01_reflectance_maps.ipynb",
    "02_sphere_experiment.ipynb",
    "03_uniqueness_light_placement.ipynb",
    "04_reflectance_fitting.ipynb",
    "05_surfaces_integration.ipynb",
}


def test_all_notebooks_present_and_clean():
    assert EXPECTED <= {p.name for p in NOTEBOOKS}
    for p in NOTEBOOKS:
        nb = nbformat.read(p, as_version=4)
        nbformat.validate(nb)
        assert nb.cells[0].cell_type == "markdown"
        for cell in nb.cells:
            if cell.cell_type == "code":
                assert not cell.outputs, f"{p.name}: outputs are stored"
                assert cell.execution_count is None


def _kernel_python(tmp_path) -> str | None:
    """The interpreter the ``python3`` kernel would run, or None if it cannot start."""
    nb = nbformat.v4.new_notebook(
        cells=[nbformat.v4.new_code_cell("import sys; print(sys.executable)")]
    )
    client = nbclient.NotebookClient(nb, timeout=120, kernel_name="python3",
                                     resources={"metadata": {"path": str(tmp_path)}})
    try:
        client.execute()
    except Exception:
        return None
    return nb.cells[0].outputs[0]["text"].strip()


@pytest.fixture(scope="module")
def use_kernel(tmp_path_factory) -> bool:
    exe = _kernel_python(tmp_path_factory.mktemp("kernel"))
    return exe is not None and os.path.realpath(exe) == os.path.realpath(sys.executable)


def _run_in_process(nb, cwd: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ns: dict = {"__name__": "__main__"}
    old = os.getcwd()
    os.chdir(cwd)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # as in a kernel, warnings are not errors here
            for cell in nb.cells:
                if cell.cell_type == "code":
                    exec(compile(cell.source, "<notebook cell>", "exec"), ns)
    finally:
        os.chdir(old)
        plt.close("all")


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_runs(path, tmp_path, use_kernel, monkeypatch):
    nb = nbformat.read(path, as_version=4)
    monkeypatch.setenv("MPLBACKEND", "Agg")
    if use_kernel:
        client = nbclient.NotebookClient(nb, timeout=600, kernel_name="python3",
                                         resources={"metadata": {"path": str(tmp_path)}})
        client.execute()
        errors = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs
                  if o.output_type == "error"]
        assert not errors
    else:
        _run_in_process(nb, tmp_path)
