"""The object encoder (latent.cae) and the orbax checkpoints (latent.checkpoint), on tiny CPU
configs: 16x16 synthetic depth images of discs, two narrow layers."""

import dataclasses
import json
import os

import jax
import jax.extend
import jax.numpy as jnp
import numpy as np
import pytest

from latent import cae, checkpoint

CFG = cae.CAEConfig(channels=(8, 4), image_size=16, code_dim=3, epochs=60, batch_size=16,
                    bn_momentum=0.9, seed=0)


def discs(n, size=16, seed=0):
    """Depth images (m) of flat-topped discs of random radius, height and small offset on a
    table at 0.75 m."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[:size, :size] + 0.5
    r = rng.uniform(2.0, 6.0, n)
    h = rng.uniform(0.05, 0.15, n)
    cx, cy = (size / 2 + rng.uniform(-1.5, 1.5, (2, n)))
    inside = ((xx - cx[:, None, None]) ** 2 + (yy - cy[:, None, None]) ** 2
              < r[:, None, None] ** 2)
    return np.where(inside, 0.75 - h[:, None, None], 0.75).astype(np.float32)


@pytest.fixture(scope="module")
def images():
    return discs(48)


@pytest.fixture(scope="module")
def trainer():
    return cae.make_cae_trainer(CFG)


@pytest.fixture(scope="module")
def fitted(images):
    return cae.fit_cae(images, CFG, progress=False)


@pytest.fixture(scope="module")
def state(fitted):
    return fitted[0]


def test_config_defaults_are_the_papers():
    cfg = cae.CAEConfig()
    assert cfg.channels == (512, 256, 128, 64, 32, 16, 8)
    assert (cfg.image_size, cfg.code_dim, cfg.learning_rate) == (128, 8, 1.0)
    assert cfg.bottleneck_size == 1 and cfg.bottleneck == "conv"
    assert CFG.bottleneck == "dense" and CFG.bottleneck_size == 4
    assert cae.CAEConfig.from_dict(cfg.to_dict()) == cfg
    assert cae.CAEConfig(channels=[4, 2], image_size=8).channels == (4, 2)  # list -> tuple


@pytest.mark.parametrize("kwargs, match", [
    (dict(channels=()), "non-empty"),
    (dict(channels=(8, 0)), "non-empty positive"),
    (dict(image_size=100), "divisible by 2\\*\\*len"),
    (dict(kernel=2), "odd"),
    (dict(depth_min=0.75, depth_max=0.6), "depth_min < depth_max"),
    (dict(learning_rate=0.0), "learning_rate"),
    (dict(batch_size=0), "batch_size"),
    (dict(dtype="float16"), "dtype must be one of"),
])
def test_bad_config_raises(kwargs, match):
    with pytest.raises(ValueError, match=match):
        cae.CAEConfig(**kwargs)


def test_scaling_maps_table_to_0_and_near_to_1():
    d = jnp.array([0.80, 0.75, 0.675, 0.60, 0.50])
    np.testing.assert_allclose(cae.scale_depth(d, CFG), [0.0, 0.0, 0.5, 1.0, 1.0], atol=1e-6)
    np.testing.assert_allclose(cae.unscale_depth(cae.scale_depth(d[1:4], CFG), CFG), d[1:4],
                               atol=1e-6)


def test_shapes(state, images):
    codes = cae.encode(state, images)
    assert codes.shape == (len(images), CFG.code_dim) and codes.dtype == jnp.float32
    recon = np.asarray(cae.reconstruct(state, images[:5]))  # 5: not a multiple of the chunk
    assert recon.shape == (5, 16, 16)
    assert np.all((recon >= CFG.depth_min - 1e-6) & (recon <= CFG.depth_max + 1e-6))
    assert int(state.step) == CFG.epochs * (len(images) // CFG.batch_size)


def test_conv_bottleneck_has_no_dense():
    cfg = cae.CAEConfig(channels=(4, 2), image_size=4, code_dim=2, batch_size=4)
    assert cfg.bottleneck == "conv"
    init = cae.make_cae_trainer(cfg).init
    st = jax.eval_shape(lambda k: init(k, np.full((1, 4, 4), 0.7)), jax.random.PRNGKey(0))
    assert "code" not in st.params["encoder"] and "uncode" not in st.params["decoder"]
    assert st.params["encoder"]["conv1"]["kernel"].shape == (3, 3, 4, 2)


def test_loss_falls_on_discs(fitted, images, trainer):
    state, history = fitted
    loss = history["loss"]
    assert loss.shape == (CFG.epochs,) and np.all(np.isfinite(loss))
    assert loss[-1] < 0.5 * loss[0]
    init = trainer.init(jax.random.PRNGKey(0), images)
    before, after = cae.reconstruction_error(init, images), history["final"]
    floor = after["bce_floor"]
    assert after["bce"] - floor < 0.25 * (before["bce"] - floor)
    assert after["object_rmse_m"] < before["object_rmse_m"]
    assert after["rmse_m"] < 0.5 * before["rmse_m"]


def _conv_dtypes(cfg, images):
    """The operand dtype of every convolution in one training step's forward and backward."""
    trainer = cae.make_cae_trainer(cfg)
    st = trainer.init(jax.random.PRNGKey(0), images)
    jaxpr = jax.make_jaxpr(lambda s, x: trainer.train_step(s, x, validate=False))(st, images)
    found = []

    def walk(jx):
        for eqn in jx.eqns:
            if eqn.primitive.name == "conv_general_dilated":
                found.append(str(eqn.invars[0].aval.dtype))
            for sub in jax.extend.core.jaxprs_in_params(eqn.params):
                walk(sub)

    walk(jaxpr.jaxpr)
    return st, found


def test_mixed_precision_computes_in_bfloat16_and_trains_like_float32(fitted, images):
    """dtype="bfloat16": the wide convolutions run in bfloat16, parameters, codes and loss stay
    float32, and training on the discs ends near float32's loss (the same steps and keys)."""
    bf16 = dataclasses.replace(CFG, dtype="bfloat16")
    st, convs = _conv_dtypes(bf16, images[:16])
    _, convs32 = _conv_dtypes(CFG, images[:16])
    assert set(convs32) == {"float32"}
    assert convs.count("bfloat16") >= len(convs) - 3  # all but the output layer's (fwd, bwd)
    assert "float32" in convs  # the output layer
    assert all(x.dtype == jnp.float32 for x in jax.tree.leaves((st.params, st.batch_stats)))
    state16, history16 = cae.fit_cae(images, bf16, progress=False)
    codes = cae.encode(state16, images)
    assert codes.dtype == jnp.float32 and np.isfinite(np.asarray(codes)).all()
    floor = fitted[1]["final"]["bce_floor"]
    excess32 = fitted[1]["final"]["bce"] - floor
    excess16 = history16["final"]["bce"] - floor
    assert history16["loss"][-1] < 0.5 * history16["loss"][0]
    assert abs(excess16 - excess32) < 0.25 * excess32, (excess16, excess32)


def test_default_dtype_leaves_stored_cae_keys_unchanged():
    """dtype joined CAEConfig later: at its default it is left out of the stage hash (every
    stored CAE stays reusable); set, it changes the hash."""
    from experiments import configs

    assert "dtype" not in configs._hashed_fields(cae.CAEConfig())
    assert configs.config_hash(cae.CAEConfig(dtype="bfloat16")) != \
        configs.config_hash(cae.CAEConfig())
    assert cae.CAEConfig.from_dict({k: v for k, v in cae.CAEConfig().to_dict().items()
                                    if k != "dtype"}) == cae.CAEConfig()


def test_codes_separate_disc_sizes(state, images):
    """The code must carry what the images differ by: the nearest codes are of similar discs."""
    codes = np.asarray(cae.encode(state, images))
    d = np.linalg.norm(codes[:, None] - codes[None], axis=-1)
    np.fill_diagonal(d, np.inf)
    nearest = d.argmin(axis=1)
    area = (images < 0.749).sum(axis=(1, 2))
    typical = np.abs(area[:, None] - area[None]).mean()
    assert np.abs(area - area[nearest]).mean() < 0.5 * typical


def test_encode_is_deterministic(state, images):
    a = np.asarray(cae.encode(state, images))
    b = np.asarray(cae.encode(state, images[::-1]))[::-1]  # other chunking of the same images
    np.testing.assert_array_equal(a, np.asarray(cae.encode(state, images)))
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)


def test_same_key_same_params(trainer, images):
    a = trainer.init(jax.random.PRNGKey(3), images)
    b = trainer.init(jax.random.PRNGKey(3), images[:1])
    c = trainer.init(jax.random.PRNGKey(4), images)
    assert jax.tree.all(jax.tree.map(lambda u, v: bool(jnp.array_equal(u, v)), a.params,
                                     b.params))
    assert not np.array_equal(a.params["encoder"]["conv0"]["kernel"],
                              c.params["encoder"]["conv0"]["kernel"])


def test_training_is_reproducible(trainer, images):
    st = trainer.init(jax.random.PRNGKey(1), images)
    key = jax.random.PRNGKey(7)
    a, la = trainer.train_epoch(st, key, images)
    b, lb = trainer.train_epoch(st, key, images)
    assert float(la) == float(lb)
    np.testing.assert_array_equal(a.params["decoder"]["out"]["kernel"],
                                  b.params["decoder"]["out"]["kernel"])


def test_an_epoch_of_one_step_is_that_step_on_the_shuffled_images(trainer, images):
    """An epoch of one batch runs as one program (order, step and mean): the step that
    train_step takes on the images of the epoch's order, bit for bit."""
    st = trainer.init(jax.random.PRNGKey(1), images)
    key, n = jax.random.PRNGKey(7), CFG.batch_size + 4  # one batch; 4 images left out
    a, la = trainer.train_epoch(st, key, images[:n])
    b, lb = trainer.train_step(st, images[:n][np.asarray(jax.random.permutation(key, n))
                                              [:CFG.batch_size]])
    assert float(la) == float(lb)
    assert jax.tree.all(jax.tree.map(lambda u, v: bool(jnp.array_equal(u, v)), a.params,
                                     b.params))


def test_fit_reads_an_epochs_loss_only_once_later_epochs_are_queued(images, monkeypatch):
    """fit_cae waits for an epoch (reads its loss) only when EPOCHS_IN_FLIGHT later ones are
    queued, and for the rest at the end: the device never idles between epochs for Python."""
    from latent.cae import fit as cae_fit

    events, real = [], cae.make_cae_trainer(CFG)

    class Loss:
        def __init__(self, epoch, value):
            self.epoch, self.value = epoch, value

        def __float__(self):
            events.append(("read", self.epoch))
            return float(self.value)

    def train_epoch(state, key, x, validate=True):
        epoch = sum(e[0] == "run" for e in events)
        events.append(("run", epoch))
        state, loss = real.train_epoch(state, key, x, validate)
        return state, Loss(epoch, loss)

    monkeypatch.setattr(cae_fit, "make_cae_trainer",
                        lambda cfg: real._replace(train_epoch=train_epoch))
    epochs, lag = 7, cae_fit.EPOCHS_IN_FLIGHT
    _, history = cae_fit.fit_cae(images, dataclasses.replace(CFG, epochs=epochs), progress=False)
    expected = []
    for e in range(epochs):
        expected.append(("run", e))
        if e >= lag:
            expected.append(("read", e - lag))
    expected += [("read", e) for e in range(epochs - lag, epochs)]
    assert events == expected
    assert len(history["loss"]) == len(history["epoch_s"]) == epochs


def test_recalibration_pools_exactly(trainer, state, images):
    """Chunked recalibration (16 + 16 + 16) pools to the statistics of one pass over all 48 (in
    the first BatchNorm; deeper ones see each chunk's own normalisation, so differ a little)."""
    cfg48 = dataclasses.replace(CFG, batch_size=48)
    a = trainer.recalibrate(state, images).batch_stats["encoder"]["bn0"]
    b = cae.make_cae_trainer(cfg48).recalibrate(state.replace(cfg=cfg48), images)
    b = b.batch_stats["encoder"]["bn0"]
    np.testing.assert_allclose(a["mean"], b["mean"], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(a["var"], b["var"], rtol=1e-4, atol=1e-6)


def test_recalibration_compiles_only_its_chunk_statistics(images):
    """The chunks' statistics are pooled on the host: eagerly on a device, every BatchNorm
    layer's shape compiled six small programs (42 at the paper's width)."""
    from experiments.compile_clock import CompileClock

    cfg = dataclasses.replace(CFG, channels=(5, 3))  # layer shapes no other test compiles
    trainer = cae.make_cae_trainer(cfg)
    state = trainer.init(jax.random.PRNGKey(0), images)
    mark = CompileClock.mark()
    stats = trainer.recalibrate(state, images).batch_stats
    assert set(CompileClock.since(mark).by_name) <= {"_chunk_stats"}
    assert all(leaf.dtype == np.float32 for leaf in jax.tree.leaves(stats))


def test_interaction_codes(state, images):
    index = np.array([3, 3, 0, 47, 5])
    codes = cae.interaction_codes(state, images, index)
    np.testing.assert_array_equal(codes, np.asarray(cae.encode(state, images))[index])
    with pytest.raises(ValueError, match="image_index"):
        cae.interaction_codes(state, images, np.array([48]))


@pytest.mark.slow
def test_interrupted_training_resumes_bit_identical(fitted, images, tmp_path):
    """A training stopped after 20 of 60 epochs with its checkpoint resumes at epoch 20 and ends
    with the uninterrupted run's parameters, losses and codes, bit for bit; a checkpoint of
    another training or an unreadable one is replaced by a training from the start."""
    path, lines = str(tmp_path / "training"), []
    short = dataclasses.replace(CFG, epochs=20)
    _, part = cae.fit_cae(images, short, progress=False, checkpoint=path, checkpoint_s=0.0)
    assert part["resumed_at"] == 0 and os.path.isdir(path)
    state, history = cae.fit_cae(images, CFG, progress=False, checkpoint=path,
                                 checkpoint_s=1e9, log=lines.append)
    assert history["resumed_at"] == 20
    assert lines == ["CAE: resuming from the training checkpoint at epoch 20 of 60"]
    full_state, full = fitted
    np.testing.assert_array_equal(history["loss"], full["loss"])
    np.testing.assert_array_equal(history["loss"][:20], part["loss"])
    for a, b in zip(jax.tree.leaves(state.arrays()), jax.tree.leaves(full_state.arrays()),
                    strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(cae.encode(state, images), cae.encode(full_state, images))

    # the 20-epoch checkpoint is not the training of another tag, nor of fewer epochs
    lines.clear()
    _, other = cae.fit_cae(images, short, progress=False, checkpoint=path, tag="highest",
                           log=lines.append)
    assert other["resumed_at"] == 0 and "of another training" in lines[0]
    np.testing.assert_array_equal(other["loss"], part["loss"])
    lines.clear()
    _, fewer = cae.fit_cae(images, dataclasses.replace(CFG, epochs=10), progress=False,
                           checkpoint=path, log=lines.append)
    assert fewer["resumed_at"] == 0 and "of another training" in lines[0]
    broken = str(tmp_path / "broken")
    os.makedirs(broken)
    with open(os.path.join(broken, "garbage"), "w") as f:
        f.write("not a checkpoint")
    lines.clear()
    _, fresh = cae.fit_cae(images, short, progress=False, checkpoint=broken, log=lines.append)
    assert fresh["resumed_at"] == 0 and "unreadable" in lines[0]
    np.testing.assert_array_equal(fresh["loss"], part["loss"])


def test_save_restore_gives_identical_codes(state, images, tmp_path):
    path = tmp_path / "cae"
    cae.save_cae(str(path), state, {"note": "test"})
    restored, meta = cae.load_cae(str(path))
    assert meta == {"note": "test"} and restored.cfg == state.cfg
    assert jax.tree.structure(restored) == jax.tree.structure(state)
    for u, v in zip(jax.tree.leaves(state), jax.tree.leaves(restored), strict=True):
        assert u.dtype == v.dtype
        np.testing.assert_array_equal(np.asarray(u), np.asarray(v))
    codes = np.asarray(cae.encode(state, images))
    # the restored arrays are uncommitted, as the trained ones: the compiled encoder serves
    # both (committed arguments, as orbax restores them, would compile it again)
    from experiments.compile_clock import CompileClock

    mark = CompileClock.mark()
    np.testing.assert_array_equal(codes, np.asarray(cae.encode(restored, images)))
    assert CompileClock.since(mark).programs == 0
    with pytest.raises(FileExistsError):
        cae.save_cae(str(path), state)


def test_a_checkpoint_without_the_optimizer_is_smaller_and_encodes_the_same(state, images,
                                                                            tmp_path):
    """optimizer=False leaves Adadelta's two accumulators out: the restored state encodes and
    reconstructs bit for bit, and its optimiser state is the fresh one."""
    full, lean = tmp_path / "full", tmp_path / "lean"
    cae.save_cae(str(full), state)
    cae.save_cae(str(lean), state, optimizer=False)

    def size(p):
        return sum(f.stat().st_size for f in p.rglob("*") if f.is_file())

    assert size(lean) < 0.6 * size(full)
    restored, _ = cae.load_cae(str(lean))
    for name in ("params", "batch_stats", "step"):
        for u, v in zip(jax.tree.leaves(getattr(state, name)),
                        jax.tree.leaves(getattr(restored, name)), strict=True):
            np.testing.assert_array_equal(np.asarray(u), np.asarray(v))
    fresh = cae.make_cae_trainer(CFG).init(jax.random.PRNGKey(5), images).opt_state
    assert jax.tree.structure(restored.opt_state) == jax.tree.structure(state.opt_state)
    for u, v in zip(jax.tree.leaves(fresh), jax.tree.leaves(restored.opt_state), strict=True):
        np.testing.assert_array_equal(np.asarray(u), np.asarray(v))
    np.testing.assert_array_equal(np.asarray(cae.encode(state, images)),
                                  np.asarray(cae.encode(restored, images)))
    np.testing.assert_array_equal(np.asarray(cae.reconstruct(state, images[:8])),
                                  np.asarray(cae.reconstruct(restored, images[:8])))


def test_checkpoint_generic(tmp_path):
    tree = {"w": jnp.arange(6.0).reshape(2, 3), "n": np.int32(4), "l": [np.ones(2, np.float16)]}
    path = checkpoint.save(tmp_path / "t", tree, {"a": (1, 2)})
    got, meta = checkpoint.restore(path)
    assert meta == {"a": [1, 2]} and checkpoint.read_metadata(path) == meta
    assert isinstance(got["w"], jax.Array) and isinstance(got["l"][0], np.ndarray)
    np.testing.assert_array_equal(got["w"], tree["w"])
    assert got["n"].dtype == np.int32 and got["l"][0].dtype == np.float16
    checkpoint.save(path, {"w": jnp.zeros(2)}, overwrite=True)
    got, meta = checkpoint.restore(path, target={"w": jax.ShapeDtypeStruct((2,), jnp.float32)})
    assert meta == {} and list(got) == ["w"]
    with pytest.raises(ValueError, match="target wants"):
        checkpoint.restore(path, target={"w": jnp.zeros(2, jnp.int32)})
    with pytest.raises(FileNotFoundError):
        checkpoint.restore(tmp_path / "missing")
    with pytest.raises(TypeError, match="JSON"):
        checkpoint.save(tmp_path / "u", tree, {"bad": object()})


def test_checkpoints_saved_from_two_threads_at_once_all_restore(tmp_path):
    """Two threads saving and overwriting their own checkpoints at the same time (the sweep's
    explorations on an accelerator): each ends with what it wrote last."""
    import threading

    errors = []

    def work(name):
        try:
            for i in range(6):
                checkpoint.save(tmp_path / name, {"x": np.full(64, i, np.float32)},
                                {"i": i}, overwrite=True)
        except Exception as e:  # noqa: BLE001  (reported below)
            errors.append(e)

    threads = [threading.Thread(target=work, args=(name,)) for name in ("a", "b")]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    for name in ("a", "b"):
        got, meta = checkpoint.restore(tmp_path / name)
        assert meta == {"i": 5} and np.all(np.asarray(got["x"]) == 5)


def test_checkpoint_written_on_another_device_restores_here(tmp_path):
    """A GPU sweep's checkpoints must restore on a CPU: orbax records each jax.Array's device,
    and without an explicit target sharding it refuses another topology."""
    tree = {"w": jnp.arange(3.0), "n": np.arange(2)}
    path = checkpoint.save(tmp_path / "t", tree)
    sharding_file = os.path.join(path, "state", "_sharding")
    with open(sharding_file) as f:
        recorded = json.load(f)
    platform = jax.devices()[0].platform
    assert recorded and all(f"{platform}:0" in v for v in recorded.values())
    with open(sharding_file, "w") as f:  # as written on a GPU machine
        json.dump({k: v.replace(f"{platform}:0", "cuda:0") for k, v in recorded.items()}, f)
    for target in (None, {"w": jax.ShapeDtypeStruct((3,), jnp.float32),
                          "n": jax.ShapeDtypeStruct((2,), np.asarray(tree["n"]).dtype)}):
        got, _ = checkpoint.restore(path, target=target)
        np.testing.assert_array_equal(got["w"], tree["w"])
        np.testing.assert_array_equal(got["n"], tree["n"])
        assert isinstance(got["w"], jax.Array)


@pytest.mark.parametrize("bad, match", [
    (np.full((2, 16, 15), 0.7), r"shape \[N, 16, 16\]"),
    (np.full((16, 16), 0.7), r"shape \[N, 16, 16\]"),
    (np.zeros((0, 16, 16)), "at least one"),
    (np.where(np.eye(16, dtype=bool), np.nan, 0.7)[None], "non-finite"),
    (np.full((1, 16, 16), "a"), "real numbers"),
])
def test_bad_images_raise(state, trainer, bad, match):
    with pytest.raises(ValueError, match=match):
        cae.encode(state, bad)
    with pytest.raises(ValueError, match=match):
        trainer.train_epoch(state, jax.random.PRNGKey(0), bad)


def test_reconstruction_png(state, images, tmp_path):
    from experiments import figures

    path = figures.cae_reconstructions(state, images[:8], str(tmp_path / "r.png"), columns=4)
    with open(path, "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"
