"""Shared fixtures. Compiled functions are session-scoped: each new jitted shape costs seconds."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import pytest  # noqa: E402

import mjx_sim  # noqa: E402,F401  (sets XLA flags before jax is imported)
from mjx_sim import dataset, rollout  # noqa: E402


@pytest.fixture(scope="session")
def configs():
    return dataset.StageConfigs()


@pytest.fixture(scope="session")
def planner(configs):
    """The jitted, vmapped planner (one compile per batch size)."""
    return jax.jit(jax.vmap(rollout.make_planner(configs.scene, configs.action)))


@pytest.fixture(scope="session")
def make_plan(planner, configs):
    """Plans for lists of (object_type, variant, radius_or_yaw, r_path, phi_path, gripper)."""
    import jax.numpy as jnp
    import numpy as np

    from mjx_sim import scene

    def make(rows, noise_xy=None):
        cols = list(zip(*rows, strict=True))
        types = np.array([scene.OBJECT_TYPES.index(t) for t in cols[0]])
        value = np.asarray(cols[2], np.float32)
        is_cup = types == 0
        radius = np.where(is_cup, configs.scene.objects.cup_radius, value)
        yaw = np.where(is_cup, value, 0.0)
        n = len(rows)
        noise = np.zeros((n, 2), np.float32) if noise_xy is None else noise_xy
        return planner(jnp.asarray(cols[1], jnp.int32), jnp.asarray(types),
                       jnp.asarray(radius, jnp.float32), jnp.asarray(yaw, jnp.float32),
                       jnp.asarray(noise, jnp.float32), jnp.asarray(cols[3], jnp.float32),
                       jnp.asarray(cols[4], jnp.float32), jnp.asarray(cols[5]))

    return make
