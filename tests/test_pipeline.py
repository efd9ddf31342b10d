"""The main comparison end to end on a tiny simulated dataset (CPU)."""

import dataclasses

import numpy as np
import pytest

from experiments import configs, figures, pipeline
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


def main_comparison(data, codes, n_runs, explore=EXPLORE, test_fraction=0.2):
    """The main comparison from the pieces the sweep runs it with."""
    pool = pipeline.make_pool(data, codes)
    keys, run_ids = pipeline.RunKeys(0), np.arange(n_runs)
    tests = pipeline.test_masks(keys, run_ids, len(pool.rows), test_fraction)
    labels = {m: pipeline.region_labels(keys, run_ids, m, pool, REGIONS)[0]
              for m in pipeline.METHOD_ORDER}
    out = pipeline.explore_methods(explore, pool, labels, tests, keys, "explore/main")
    return {m: dict(out[m], labels=labels[m]) for m in pipeline.METHOD_ORDER}


@pytest.mark.slow  # about 20 s; the tiny sweep's tests run the same pieces in the fast tier
def test_main_comparison_runs_every_method(data, tmp_path):
    codes = regions.standin_image_codes(data.images)
    res = main_comparison(data, codes, n_runs=2)
    assert list(res) == list(pipeline.METHOD_ORDER)
    n = int(data.valid.sum())
    for method, r in res.items():
        assert r["mse"].shape == (2, EXPLORE.steps), method
        assert r["labels"].shape == (2, n)
        assert np.isfinite(r["mse"]).all() and np.isfinite(r["initial_mse"]).all()
        assert set(np.unique(r["region"])) <= set(range(EXPLORE.n_regions))
    # runs of one method differ (own keys), and methods differ
    assert not np.array_equal(res["random"]["labels"][0], res["random"]["labels"][1])
    figures.mse_curves({m: r["mse"] for m, r in res.items()}, str(tmp_path / "mse"))
    assert (tmp_path / "mse.png").stat().st_size > 0


def _variant(**kw):
    args = dict(name="v", label="v", methods=configs.ALL_METHODS, n_runs=1, explore=EXPLORE,
                regions=REGIONS) | kw
    return configs.Variant(**args)


def test_mismatched_region_count_fails():
    with pytest.raises(ValueError, match="regions"):
        _variant(explore=dataclasses.replace(EXPLORE, n_regions=4))


@pytest.mark.parametrize("kwargs", [dict(n_runs=0), dict(methods=("telepathy",)),
                                    dict(methods=())])
def test_bad_variant_config(kwargs):
    with pytest.raises(ValueError):
        _variant(**kwargs)


def test_bad_test_fraction():
    for fraction in (0.0, 1.0):
        with pytest.raises(ValueError, match="test_fraction"):
            dataclasses.replace(configs.get_preset("tiny"), test_fraction=fraction)


class _Captured(Exception):
    pass


def test_the_test_rows_width_does_not_follow_the_labels(monkeypatch):
    """Two labellings of the same test splits (balanced over 3 regions, and all in one) run
    with one evaluation width, the most test rows of a run: a width from the labels would
    change the compiled program whenever the dataset's last bits do (as between processes on
    a GPU), and miss the persistent compilation cache."""
    from im.exploration import evaluation_width

    rng = np.random.default_rng(2)
    n = 3000
    scaled = tuple(rng.random((n, d)).astype(np.float32) for d in (8, 5, 5))
    pool = pipeline.Pool(np.arange(n), *scaled, scaled)
    tests = rng.random((2, n)) < 0.2  # about 600 test rows a run, 200 a balanced region
    widths = []

    def capture(*args, eval_width=None, **kwargs):
        widths.append(eval_width)
        raise _Captured

    monkeypatch.setattr(pipeline, "run_many", capture)
    balanced = np.tile(np.arange(n) % 3, (2, 1))
    lumped = np.where(tests, 0, 1 + np.arange(n) % 2)
    for labels in (balanced, lumped):
        with pytest.raises(_Captured):
            pipeline.explore_methods(EXPLORE, pool, {"random": labels}, tests,
                                     pipeline.RunKeys(0), "w")
    assert widths[0] == widths[1] == evaluation_width(tests) >= tests.sum(axis=1).max()
    # stand-in labels (every one 0) for compiling ahead: the same width
    with pytest.raises(_Captured):
        pipeline.explore_parts([pipeline.stand_in_part(EXPLORE, ["random"], tests, "w")], pool,
                               pipeline.RunKeys(0), compile_only=True)
    assert widths[2] == widths[0]
    with pytest.raises(ValueError, match="adaptive regions"):
        pipeline.stand_in_part(configs.adaptive_regions(EXPLORE), ["random"], tests, "w")


@pytest.mark.slow  # about 10 s: one exploration compiled
def test_a_chunk_pads_every_batch_to_one_compiled_shape():
    """explore_parts with a chunk: batches of 3 and 11 runs of one program (a fixed theta and
    epsilon apart) run as calls of 4 runs, compiled once; each run as in a batch of its own
    size."""
    from im import exploration
    from mjx_sim import devices

    rng = np.random.default_rng(1)
    n = 300
    scaled = tuple(rng.random((n, d)).astype(np.float32) for d in (8, 5, 5))
    pool = pipeline.Pool(np.arange(n), *scaled, scaled)
    small = dataclasses.replace(EXPLORE, steps=5, k=4, initial_samples=8, hidden=8)
    keys = pipeline.RunKeys(0)
    labels = {"random": rng.integers(0, 3, (11, n))}
    tests = rng.random((11, n)) < 0.2
    three = pipeline.explore_methods(dataclasses.replace(small, theta=3), pool,
                                     {"random": labels["random"][:3]}, tests[:3], keys, "s",
                                     chunk=4)["random"]
    eleven = pipeline.explore_methods(dataclasses.replace(small, epsilon=0.5), pool, labels,
                                      tests, keys, "t", chunk=4)["random"]
    assert three["mse"].shape == (3, 5) and eleven["mse"].shape == (11, 5)
    explorer = pipeline._explorer(dataclasses.replace(pipeline.program_config(small),
                                                      n_regions=3), 13, 5)
    fn = exploration._sharded_run(explorer.run, devices.runs_mesh(None))
    assert fn._cache_size() == 1
    alone = pipeline.explore_methods(dataclasses.replace(small, theta=3), pool,
                                     {"random": labels["random"][:3]}, tests[:3], keys, "s")
    np.testing.assert_allclose(three["mse"], alone["random"]["mse"], rtol=1e-5)
