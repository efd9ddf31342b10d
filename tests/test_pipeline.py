"""The main comparison end to end on a tiny simulated dataset (CPU)."""

import dataclasses

import numpy as np
import pytest

from experiments import pipeline
from im.config import ExplorationConfig
from latent import regions
from latent.clustering import ClusterConfig
from latent.triplet import TripletConfig
from mjx_sim import dataset

EXPLORE = ExplorationConfig(steps=3, k=2, initial_samples=4, hidden=16, n_regions=3, theta=2,
                            batch_size=8)
REGIONS = regions.RegionConfigs(region=regions.RegionConfig(bootstrap_size=40),
                                triplet=TripletConfig(epochs=30),
                                cluster=ClusterConfig(n_regions=3))


@pytest.fixture(scope="module")
def data(configs):
    grid = dataset.DatasetConfig(n_object_values=3, n_path_radii=1, n_directions=4, engine="c")
    return dataset.generate(dataclasses.replace(configs, dataset=grid), progress=False, log=None)


def test_main_comparison_runs_every_method(data, tmp_path):
    codes = regions.standin_image_codes(data.images)
    cfg = pipeline.ComparisonConfig(n_runs=2)
    res = pipeline.main_comparison(data, codes, cfg, EXPLORE, REGIONS, log=None)
    assert list(res) == list(pipeline.METHOD_ORDER)
    n = int(data.valid.sum())
    for method, r in res.items():
        assert r["mse"].shape == (2, EXPLORE.steps), method
        assert r["labels"].shape == (2, n)
        assert np.isfinite(r["mse"]).all() and np.isfinite(r["initial_mse"]).all()
        assert set(np.unique(r["region"])) <= set(range(EXPLORE.n_regions))
    # runs of one method differ (own keys), and methods differ
    assert not np.array_equal(res["random"]["labels"][0], res["random"]["labels"][1])
    pipeline.plot_mse(res, tmp_path / "mse.png")
    assert (tmp_path / "mse.png").stat().st_size > 0


def test_mismatched_region_count_fails(data):
    codes = regions.standin_image_codes(data.images)
    with pytest.raises(ValueError, match="regions"):
        pipeline.main_comparison(data, codes, pipeline.ComparisonConfig(n_runs=1),
                                 dataclasses.replace(EXPLORE, n_regions=4), REGIONS, log=None)


@pytest.mark.parametrize("kwargs", [dict(n_runs=0), dict(test_fraction=1.0),
                                    dict(methods=("telepathy",))])
def test_bad_comparison_config(kwargs):
    with pytest.raises(ValueError):
        pipeline.ComparisonConfig(**kwargs)
