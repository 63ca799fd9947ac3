"""``examples/quickstart.ipynb`` runs from top to bottom on a CPU (as a user in Colab would),
in a folder outside the repository: the package (with its shipped networks) is all it needs."""

import re
import shutil
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
NOTEBOOK = REPO_ROOT / "examples" / "quickstart.ipynb"


@pytest.mark.slow
def test_quickstart_notebook_runs(tmp_path, monkeypatch):
    import nbformat
    from nbclient import NotebookClient

    work, site = tmp_path / "work", tmp_path / "site"  # no repository (and no project data folder) around the notebook
    work.mkdir(), site.mkdir()
    shutil.copy(NOTEBOOK, work / NOTEBOOK.name)
    (site / "reachjax").symlink_to(REPO_ROOT / "reachjax")  # the package under test alone, as installed
    monkeypatch.setenv("PYTHONPATH", str(site))
    nb = nbformat.read(work / NOTEBOOK.name, as_version=4)
    NotebookClient(nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(work)}}).execute()
    outputs = "\n".join(o.get("text", "") for cell in nb.cells if cell.cell_type == "code"
                        for o in cell.get("outputs", []) if o.get("output_type") == "stream")
    assert "('multivehicle_avoid', 'dubins3d_expert_avoid'" in outputs  # rj.pretrained_names()
    assert "multivehicle (256,)" in outputs and "certified volume" in outputs
    assert "violations 0 certified volume" in outputs and "trained to step 150" in outputs
    certified, known = (float(v) for v in re.search(r"certified volume ([0-9.]+) closed form ([0-9.]+)",
                                                    outputs).groups())
    assert abs(certified - known) < 0.01  # the closed-form safe set of the user-defined system
    images = [o for cell in nb.cells for o in cell.get("outputs", []) if "image/png" in o.get("data", {})]
    assert images, "the sweep figure is shown inline"
