"""The reproducibility notebook: jupytext percent source -> ipynb -> executed by nbclient
on the tiny configuration; every cell runs and the table it builds recomputes from its files.

The execution takes ~2 min with JAX's compilation cache filled (more from an empty one), a fifth
of the default suite, so it is ``slow`` (``python -m pytest -m slow tests/test_notebook.py``); the
default suite checks that the notebook converts and that every code cell compiles and imports
only what exists."""

from pathlib import Path

import pytest

NOTEBOOK = Path(__file__).resolve().parent.parent / "reports" / "reproducibility.py"


def test_notebook_converts_and_every_cell_compiles():
    import ast
    import importlib

    jupytext = pytest.importorskip("jupytext")
    nb = jupytext.read(NOTEBOOK)
    cells = [c.source for c in nb.cells if c.cell_type == "code"]
    assert len(cells) >= 8
    for k, src in enumerate(cells):
        tree = ast.parse(src, filename=f"{NOTEBOOK.name} cell {k}")
        for node in ast.walk(tree):  # every name the notebook imports exists in this checkout
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("crowdgp"):
                mod = importlib.import_module(node.module)
                for alias in node.names:
                    assert hasattr(mod, alias.name), f"cell {k}: {node.module}.{alias.name}"


@pytest.mark.slow
def test_notebook_runs_on_the_tiny_configuration(eth_dir, tmp_path, monkeypatch):
    jupytext = pytest.importorskip("jupytext")
    nbclient = pytest.importorskip("nbclient")
    monkeypatch.setenv("CROWDGP_NOTEBOOK_QUICK", "1")
    monkeypatch.setenv("CROWDGP_NOTEBOOK_OUT", str(tmp_path / "out"))
    monkeypatch.setenv("CROWDGP_DATA", str(eth_dir))
    nb = jupytext.read(NOTEBOOK)
    assert sum(c.cell_type == "code" for c in nb.cells) >= 8
    client = nbclient.NotebookClient(nb, timeout=900, kernel_name="python3",
                                     resources={"metadata": {"path": str(tmp_path)}})
    client.execute()
    outputs = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []))
    assert "recomputed from predictions.csv.gz and samples.nc: identical" in outputs
    for name in ("posterior.nc", "diagnostics/diagnostics.md", "forecast.png", "reproduction/table.csv",
                 "reproduction/samples.nc"):
        assert (tmp_path / "out" / name).is_file(), name
    table = (tmp_path / "out" / "reproduction" / "table.csv").read_text()
    assert "ours_nuts" in table and ",nll," in table and ",coverage_90," in table
