"""Every notebook runs top to bottom (nbclient, smoke preset, CPU) and shows what it should.

The notebooks share one results directory, in order: 02 writes the dataset and the CAE, 03 the
main comparison, 04 reads it.
"""

import os

import nbformat
import pytest
from nbclient import NotebookClient

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
NOTEBOOKS = os.path.join(ROOT, "notebooks")
# (notebook, text that must appear in its outputs, images it must display)
EXPECTED = [
    ("01_quickstart.ipynb", ["72 interactions", "lifted="], 1),
    # 02-04 take 35-75 s each on 2 cores (04 reads 03's results or makes them): the slow tier
    pytest.param("02_regions.ipynb", ["valid interactions", "category purity"], 2,
                 marks=pytest.mark.slow),
    pytest.param("03_exploration.ipynb", ["final weighted MSE", "region picks"], 2,
                 marks=pytest.mark.slow),
    pytest.param("04_statistics.ipynb", ["ANOVA F(", "mean - mean(latent)"], 3,
                 marks=pytest.mark.slow),
]


@pytest.fixture(scope="module")
def results_dir(tmp_path_factory):
    return str(tmp_path_factory.mktemp("notebook_results") / "sweep")


def _outputs(book):
    texts, images = [], 0
    for cell in book.cells:
        for out in cell.get("outputs", []):
            if out.get("output_type") == "stream":
                texts.append(out["text"])
            data = out.get("data", {})
            texts.append(data.get("text/plain", ""))
            images += "image/png" in data
    return "\n".join(texts), images


@pytest.mark.parametrize("name, must_show, n_images", EXPECTED)
def test_notebook_runs(name, must_show, n_images, results_dir, monkeypatch):
    monkeypatch.setenv("LATENT_IM_PRESET", "smoke")
    monkeypatch.setenv("LATENT_IM_RESULTS", results_dir)
    monkeypatch.setenv("PYTHONPATH", ROOT)
    with open(os.path.join(NOTEBOOKS, name)) as f:
        book = nbformat.read(f, as_version=4)
    NotebookClient(book, timeout=600, kernel_name="python3",
                   resources={"metadata": {"path": NOTEBOOKS}}).execute()
    text, images = _outputs(book)
    for s in must_show:
        assert s in text, f"{name}: {s!r} not in its output"
    assert images >= n_images, f"{name}: {images} images shown, expected >= {n_images}"
    errors = [o for c in book.cells for o in c.get("outputs", []) if o["output_type"] == "error"]
    assert not errors
