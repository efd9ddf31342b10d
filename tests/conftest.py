"""Shared fixtures. Compiled functions are session-scoped: each new jitted shape costs seconds."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("JAX_PLATFORMS", "cpu")
# entry points called in-process leave the user's compilation cache alone (tests that check the
# cache pass a directory of their own)
os.environ["LATENT_IM_COMPILE_CACHE"] = "off"

from mjx_sim import xla_flags  # noqa: E402

xla_flags.set_cpu_flags()  # MJX on a CPU; every test process starts here

import pytest  # noqa: E402

from mjx_sim import dataset, rollout  # noqa: E402


@pytest.fixture()
def batch_jaxpr_counts(monkeypatch):
    """A Counter of JAX's batchings of jaxprs (vmap's batching of loop bodies), keyed by
    (jaxpr id, equation count), filled while the test traces: a loop body counted more than
    once was traced again by the fixpoint of JAX's scan or while batching rule."""
    from collections import Counter

    batching = pytest.importorskip("jax._src.interpreters.batching")
    real, counts = batching.batch_jaxpr, Counter()

    def counting(closed_jaxpr, *args, **kwargs):
        counts[id(closed_jaxpr.jaxpr), len(closed_jaxpr.jaxpr.eqns)] += 1
        return real(closed_jaxpr, *args, **kwargs)

    monkeypatch.setattr(batching, "batch_jaxpr", counting)
    return counts


@pytest.fixture(scope="session")
def dies_on_call():
    """wrap(fn, n) -> fn that raises RuntimeError("killed") on its n-th call instead of
    running (a crash mid-way, for the resume tests); wrapper.calls holds each call's positional
    arguments."""
    def wrap(fn, n):
        def wrapper(*args, **kw):
            wrapper.calls.append(args)
            if len(wrapper.calls) == n:
                raise RuntimeError("killed")
            return fn(*args, **kw)
        wrapper.calls = []
        return wrapper
    return wrap


@pytest.fixture(scope="session")
def toy_pool():
    """A learnable toy problem (im.synthetic): outcome = tanh(linear map of the inputs),
    TOY_REGIONS regions, 20% test."""
    from im.synthetic import TOY_REGIONS, TOY_ROWS, synthetic_pool

    return synthetic_pool(TOY_ROWS, TOY_REGIONS)


@pytest.fixture(scope="session")
def configs():
    return dataset.StageConfigs()


@pytest.fixture(scope="session")
def planner(configs):
    """The process's shared row planner (`rollout.row_planner`)."""
    return rollout.row_planner(configs.scene, configs.action)


@pytest.fixture(scope="session")
def make_plan(planner, configs):
    """Plans for lists of (object_type, variant, radius_or_yaw, r_path, phi_path, gripper) rows
    of one object type; variant indexes the engine's models (value `radius_or_yaw`)."""
    import numpy as np

    def make(rows, noise_xy=None):
        types, variant, value, r_path, phi, gripper = zip(*rows, strict=True)
        assert len(set(types)) == 1, "one object type per plan"
        values = np.zeros(max(variant) + 1, np.float32)
        values[list(variant)] = value
        noise = np.zeros((len(rows), 3), np.float32)
        if noise_xy is not None:
            noise[:, :2] = noise_xy
        return rollout.plan_batch(planner, configs.scene.objects, types[0], values, variant,
                                  noise, r_path, phi, gripper)

    return make
