"""The five region methods: LatentIM, ObjectIM, ActionIM, OutcomeIM and RandomIM (paper Section V).

Every run draws its own bootstrap set (`RegionConfig.bootstrap_size` random interactions of the
pool, 700 in the paper) with its own key; the method's features of the bootstrap fit an embedding
and the clusters, and then every interaction of the pool gets the region of its embedded point.

  LatentIM   [I_enc, action, outcome] (18-D) -> triplet encoder (VAE / PCA / AE) -> clusters
  ObjectIM   I_enc                    -> min-max scaler -> clusters
  ActionIM   action                   -> min-max scaler -> clusters
  OutcomeIM  outcome                  -> min-max scaler -> clusters
  RandomIM   uniformly random labels, one per interaction

A run key is split into (bootstrap, embedding, clusters) keys the same way for every method, so the
five methods of one run share one bootstrap set. `form_regions_batch` batches R runs: bootstrap
draws and embedding fits (the VAE's whole training) are vmapped over runs; the scikit-learn
cluster fits loop; the assignment of the pool is vmapped again.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import threading
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from latent import clustering, triplet
from latent.clustering import ClusterConfig, ClusterParams
from latent.triplet import TripletConfig
from mjx_sim import devices, xla_flags


@dataclasses.dataclass(frozen=True)
class RegionConfig:
    """Region formation around the encoder and the clustering.

    bootstrap_size: random interactions drawn per run to fit the embedding and the clusters
      (paper: 700). Drawn without replacement from the pool given to `form_regions`.
    scale_features: ObjectIM / ActionIM / OutcomeIM cluster their features after the same min-max
      scaling (fitted on the bootstrap) that the triplet encoder's input gets; False clusters the
      raw features. The paper does not say; unscaled, ActionIM's clusters would be dominated by
      phi_path (range 2 pi) over r_path (range 0.05 m).
    collapse_std, max_refits: a trained triplet encoder whose bootstrap latent has a standard
      deviation below collapse_std in every dimension, or fewer distinct points than regions,
      has collapsed (a VAE's posterior collapse: it ignores its input; on the simulated data
      about 1 run in 40 at 1000 epochs). Such a run's encoder is trained again from the key
      fold_in(its embedding key, attempt), up to max_refits times, before a ValueError. Runs that
      did not collapse are unaffected: a run's result depends on its own key only.
    """

    bootstrap_size: int = 700
    scale_features: bool = True
    collapse_std: float = 1e-3
    max_refits: int = 3

    def __post_init__(self):
        if self.bootstrap_size < 1:
            raise ValueError(f"RegionConfig.bootstrap_size must be >= 1, "
                             f"got {self.bootstrap_size}")
        if not self.collapse_std >= 0:
            raise ValueError(f"RegionConfig.collapse_std must be >= 0, got {self.collapse_std}")
        if self.max_refits < 0:
            raise ValueError(f"RegionConfig.max_refits must be >= 0, got {self.max_refits}")


@dataclasses.dataclass(frozen=True)
class RegionConfigs:
    """Every config of the region stage: the bootstrap, the triplet encoder, the clustering."""

    region: RegionConfig = RegionConfig()
    triplet: TripletConfig = TripletConfig()
    cluster: ClusterConfig = ClusterConfig()

    def __post_init__(self):
        if self.region.bootstrap_size < self.cluster.n_regions:
            raise ValueError(f"bootstrap_size={self.region.bootstrap_size} is smaller than "
                             f"n_regions={self.cluster.n_regions}")

    @property
    def n_regions(self) -> int:
        return self.cluster.n_regions


# ---------------------------------------------------------------------------------------------
# the method registry


class Embedding(NamedTuple):
    """fit(key, x[n, D]) -> params; apply(params, x[N, D]) -> z[N, d]. Pure, vmappable."""

    fit: Callable
    apply: Callable


def _triplet_embedding(cfg: TripletConfig, scale_features: bool) -> Embedding:
    del scale_features  # the triplet encoder always scales its input
    enc = triplet.make_triplet_encoder(cfg)
    return Embedding(enc.fit, enc.encode)


def _feature_embedding(cfg: TripletConfig, scale_features: bool) -> Embedding:
    min_range = cfg.min_range
    if scale_features:
        return Embedding(lambda key, x: triplet.fit_scaler(x, min_range), triplet.apply_scaler)
    identity = lambda key, x: triplet.Scaler(low=jnp.zeros(x.shape[-1], x.dtype),  # noqa: E731
                                             inv_range=jnp.ones(x.shape[-1], x.dtype))
    return Embedding(identity, triplet.apply_scaler)


@dataclasses.dataclass(frozen=True)
class RegionMethod:
    """name: the paper's; features(object_codes, actions, outcomes) -> [N, D] what is clustered;
    embedding(triplet_cfg, scale_features) -> Embedding; learnt: the embedding is trained (and
    can collapse). RandomIM has neither features nor embedding: its labels are uniformly random.
    """

    name: str
    features: Callable | None
    embedding: Callable[[TripletConfig, bool], Embedding] | None
    learnt: bool = False


METHODS: dict[str, RegionMethod] = {
    "latent": RegionMethod("LatentIM", lambda c, a, o: jnp.concatenate([c, a, o], axis=-1),
                           _triplet_embedding, learnt=True),
    "object": RegionMethod("ObjectIM", lambda c, a, o: c, _feature_embedding),
    "action": RegionMethod("ActionIM", lambda c, a, o: a, _feature_embedding),
    "outcome": RegionMethod("OutcomeIM", lambda c, a, o: o, _feature_embedding),
    "random": RegionMethod("RandomIM", None, None),
}
METHOD_NAMES = {k: m.name for k, m in METHODS.items()}  # "latent" -> "LatentIM", ...
_ALIASES = {**{k: k for k in METHODS}, **{m.name.lower(): k for k, m in METHODS.items()}}


def method_key(method: str) -> str:
    """"latent", "LatentIM", "latentim" -> "latent"; a ValueError for anything else."""
    try:
        return _ALIASES[str(method).lower()]
    except KeyError:
        raise ValueError(f"unknown region method {method!r}; expected one of "
                         f"{sorted(METHODS)} or {[m.name for m in METHODS.values()]}") from None


# ---------------------------------------------------------------------------------------------
# fitted regions


@struct.dataclass
class RegionFit:
    """Everything needed to reproduce a run's labels (`apply_regions`). Leaves are arrays; a
    batch of runs stacks them on a leading axis.

    bootstrap: [B] pool rows the embedding and the clusters were fitted on.
    embedding: triplet.TripletFit (LatentIM), triplet.Scaler (ObjectIM/ActionIM/OutcomeIM) or
      None (RandomIM).
    clusters: ClusterParams, or None (RandomIM).
    cluster_key: raw key data (uint32 [2] for threefry) of the clusters' key: it seeded
      scikit-learn, or drew RandomIM's labels.
    refits: how often the run's encoder was retrained after a collapse (RegionConfig).
    """

    bootstrap: jax.Array
    embedding: Any
    clusters: ClusterParams | None
    cluster_key: jax.Array
    refits: jax.Array
    method: str = struct.field(pytree_node=False, default="latent")


def _as_keys(keys, batched: bool):
    keys = jnp.asarray(keys) if not isinstance(keys, jax.Array) else keys
    if not jax.dtypes.issubdtype(keys.dtype, jax.dtypes.prng_key):
        if keys.dtype != jnp.uint32 or keys.shape[-1:] != (2,):
            raise ValueError(f"keys must be jax.random.key(...) arrays or raw uint32 [..., 2] "
                             f"key data, got dtype {keys.dtype} shape {keys.shape}")
        keys = jax.random.wrap_key_data(keys)
    want = 1 if batched else 0
    if keys.ndim != want:
        raise ValueError(f"expected {'a 1-D array of keys [R]' if batched else 'one key'}, "
                         f"got key shape {keys.shape}")
    return keys


def check_inputs(object_codes, actions, outcomes, min_rows: int = 1):
    """The three pool arrays as float32 numpy [N, *], or a ValueError saying what is wrong."""
    arrays = {"object_codes": object_codes, "actions": actions, "outcomes": outcomes}
    out = {}
    for name, a in arrays.items():
        a = np.asarray(a)
        if a.ndim != 2 or a.shape[1] == 0:
            raise ValueError(f"{name} must be a 2-D array [N, d] with d >= 1, got shape {a.shape}")
        if not np.issubdtype(a.dtype, np.number) or np.issubdtype(a.dtype, np.complexfloating):
            raise ValueError(f"{name} must be real numbers, got dtype {a.dtype}")
        bad = ~np.isfinite(a).all(axis=1)
        if bad.any():
            raise ValueError(f"{name} has {int(bad.sum())} rows with NaN or inf (first: "
                             f"{np.flatnonzero(bad)[:5].tolist()}); drop invalid interactions")
        out[name] = a.astype(np.float32)
    sizes = {name: a.shape[0] for name, a in out.items()}
    if len(set(sizes.values())) != 1:
        raise ValueError(f"object_codes, actions and outcomes need one row per interaction, "
                         f"got {sizes}")
    n = sizes["actions"]
    if n < min_rows:
        raise ValueError(f"the pool has {n} interactions, fewer than the {min_rows} needed "
                         f"(bootstrap_size)")
    return out["object_codes"], out["actions"], out["outcomes"]


def _program_triplet(key: str, cfgs: RegionConfigs) -> TripletConfig:
    # a feature embedding reads only min_range of the triplet config: one program for every
    # triplet config (say the components' PCA and AE rows) instead of one each
    return (cfgs.triplet if METHODS[key].learnt
            else TripletConfig(min_range=cfgs.triplet.min_range))


_PROGRAMS_LOCK = threading.Lock()  # one jit object per program, whichever thread asks first


def _programs(key: str, cfgs: RegionConfigs):
    with _PROGRAMS_LOCK:
        return _compiled(key, _program_triplet(key, cfgs), cfgs.region.scale_features)


def _fit_runs(m: RegionMethod, runs: int) -> int:
    """The runs the embedding fit of `runs` runs is padded to: a learnt embedding's training
    to the nearest bucket (its cost grows with the runs), a feature method's scaler, a few
    operations a run, to at least CHEAP_RUNS, so that a preset's run counts (the paper's 40,
    30 and 10) share one program."""
    bucket = devices.bucket(runs, 8)
    return bucket if m.learnt else max(bucket, CHEAP_RUNS)


def fit_program(method: str, cfgs: RegionConfigs, runs: int) -> tuple | None:
    """What decides the embedding-fit program `form_regions_batch` compiles for `runs` runs
    of a pool (None for RandomIM, which fits nothing): calls that agree in it share one
    compile (`compile_only`)."""
    key = method_key(method)
    m = METHODS[key]
    if m.features is None:
        return None
    return (key, _program_triplet(key, cfgs), cfgs.region.scale_features,
            cfgs.region.bootstrap_size, _fit_runs(m, runs))


def embedding_settings(method: str, cfgs: RegionConfigs) -> tuple | None:
    """What a learnt embedding's training depends on besides the pool and the run's key (the
    key of `form_regions_batch`'s embeddings, the pool's fingerprint apart); None for a
    method whose embedding is not learnt."""
    key = method_key(method)
    if not METHODS[key].learnt:
        return None
    return (key, cfgs.triplet, cfgs.region.scale_features, cfgs.region.bootstrap_size)


@functools.cache
def _compiled(key: str, triplet_cfg: TripletConfig, scale_features: bool):
    """A method's jitted programs (cached per method and config):

    fit_embed(k_embed[R], boot[R, B], codes, actions, outcomes) -> (embedding fits [R], z[R, N, d])
      : the features, each run's bootstrap rows, the embedding fitted on them (vmapped over runs:
      R VAEs train at once), and every interaction embedded;
    embed(fit, codes, actions, outcomes) -> z[N, d] for one run.
    """
    m = METHODS[key]
    emb = m.embedding(triplet_cfg, scale_features)

    def fit_embed(k_embed, boot, codes, actions, outcomes):
        x = m.features(codes, actions, outcomes)
        fits = jax.vmap(emb.fit)(k_embed, x[boot])
        return fits, jax.vmap(emb.apply, in_axes=(0, None))(fits, x)

    def embed(fit, codes, actions, outcomes):
        return emb.apply(fit, m.features(codes, actions, outcomes))

    # the fits' kernels are small (a VAE of 18 -> 3 per run): compiled without autotuning
    # (`xla_flags.UNTUNED`), often beside explorations on the device
    return xla_flags.jit_untuned(fit_embed), jax.jit(embed)


@functools.partial(jax.jit, static_argnums=(1, 2))
def _draw(keys, n: int, bootstrap_size: int):
    """Per run: the bootstrap rows [R, B], the embedding keys [R], the cluster keys [R] and
    scikit-learn seeds [R] drawn from them. The same for every method."""
    split = jax.vmap(lambda k: jax.random.split(k, 3))(keys)
    k_boot, k_embed, k_cluster = split[:, 0], split[:, 1], split[:, 2]
    boot = jax.vmap(lambda k: jax.random.choice(k, n, (bootstrap_size,), replace=False))(k_boot)
    seeds = jax.vmap(clustering.seed_from_key)(k_cluster)
    return boot.astype(jnp.int32), k_embed, k_cluster, seeds


@functools.partial(jax.jit, static_argnums=(1,))
def _random_labels(keys, n: int, n_regions):
    """RandomIM: uniformly random labels [R, N], one key per run. n_regions is an argument, not
    a constant: one program for every region count, the same draws (checked for 1-8)."""
    return jax.vmap(lambda k: jax.random.randint(k, (n,), 0, n_regions, dtype=jnp.int32))(keys)


_assign_batch = jax.jit(jax.vmap(clustering.assign))
CHEAP_RUNS = 64  # runs the draws and the assignment are padded to at least (form_regions_batch)
_assign = jax.jit(clustering.assign)


def form_regions_batch(keys, method: str, object_codes, actions, outcomes,
                       cfgs: RegionConfigs = RegionConfigs(), embeddings: dict | None = None,
                       compile_only: bool = False):
    """Regions of R runs at once. keys [R] (one per run) -> (labels int32 [R, N], RegionFit with
    a leading run axis).

    object_codes [N, 8] (I_enc), actions [N, 5], outcomes [N, 5]: the pool, valid interactions
    only. Raises ValueError on bad shapes, NaN/inf, an unknown method, or a pool smaller than the
    bootstrap.

    embeddings: a dict the caller keeps between calls (None: none kept). Each run's trained
    embedding is stored in it under its key, its embedding settings and the pool, so that a later
    call for runs already fitted with the same settings (another region count or clustering of
    the same runs, or fewer of them) takes their fits instead of training again; a run's fit
    depends on its own key alone, so the labels are the same either way (tested).

    compile_only: compile the embedding fit these runs need (`fit_program`) and return None
    (nothing trained): a later call of as many runs then neither traces nor compiles it, say
    after the compile ran in another thread beside other work.
    """
    key = method_key(method)
    m = METHODS[key]
    keys = _as_keys(keys, batched=True)
    codes, acts, outs = check_inputs(object_codes, actions, outcomes, cfgs.region.bootstrap_size)
    n, runs = acts.shape[0], len(keys)
    # the device programs run on a bucket of runs (copies of run 0 after the real ones, cut
    # off on return): one compile serves every run count up to it (`_fit_runs`); the draws
    # and the assignment pad to at least CHEAP_RUNS
    cheap = max(devices.bucket(runs, 8), CHEAP_RUNS)
    size = _fit_runs(m, runs)

    def padded(a, to=size):
        return devices.pad_rows(a, to)

    def real(tree):  # sliced on the host: slicing on the device compiles per shape
        return jax.device_put(jax.tree.map(lambda a: np.asarray(a)[:runs], tree))

    padded_keys = jax.random.wrap_key_data(padded(jax.random.key_data(keys), cheap))
    boot, k_embed, k_cluster, seeds = _draw(padded_keys, n, cfgs.region.bootstrap_size)
    boot_np = np.asarray(boot)[:runs]
    boot = jax.device_put(np.asarray(boot)[:size])  # the embedding's runs, cut on the host
    cluster_key = real(jax.random.key_data(k_cluster))

    refits = np.zeros(runs, np.int32)
    if m.features is None:
        if compile_only:
            return None
        labels = np.asarray(_random_labels(k_cluster, n, np.int32(cfgs.n_regions)))[:runs]
        fit = RegionFit(bootstrap=jax.device_put(boot_np), embedding=None, clusters=None,
                        cluster_key=cluster_key, refits=refits, method=key)
        return labels, fit

    fit_embed, _ = _programs(key, cfgs)
    raw_keys = np.asarray(jax.random.key_data(k_embed))[:runs]
    if compile_only:
        fit_embed.lower(jax.random.wrap_key_data(padded(raw_keys)), boot, codes, acts,
                        outs).compile()
        return None
    store = None
    if embeddings is not None and m.learnt:
        store = embeddings.setdefault(
            (*embedding_settings(method, cfgs), _fingerprint(codes, acts, outs)), {})
    for attempt in range(cfgs.region.max_refits + 1):
        run_keys = [k.tobytes() for k in raw_keys]
        if store is not None and all(k in store for k in run_keys):
            emb, z = jax.tree.map(lambda *a: jax.device_put(np.stack(a)),
                                  *[store[k] for k in run_keys])
        else:
            emb, z = real(fit_embed(jax.random.wrap_key_data(padded(raw_keys)), boot, codes,
                                    acts, outs))
            if store is not None:  # host copies: slicing them compiles nothing
                host = jax.tree.map(np.asarray, (emb, z))
                for r, k in enumerate(run_keys):
                    store[k] = jax.tree.map(lambda a, r=r: a[r], host)
        z_np = np.asarray(z)  # [R, N, d]
        if not np.isfinite(z_np).all():
            raise FloatingPointError(f"{m.name}: the embedding produced NaN/inf "
                                     f"(diverged training?)")
        bad = (np.array([_collapsed(z_np[r, boot_np[r]], cfgs) for r in range(runs)])
               if m.learnt else np.zeros(runs, bool))
        if not bad.any():
            break
        if attempt == cfgs.region.max_refits:
            raise ValueError(f"{m.name}: the encoder of runs {np.flatnonzero(bad).tolist()} "
                             f"collapsed (latent std < {cfgs.region.collapse_std} or fewer "
                             f"distinct points than regions) {attempt + 1} times")
        # retrain only the collapsed runs from new keys; the others recompute identically
        folded = np.asarray(jax.random.key_data(jax.vmap(jax.random.fold_in, in_axes=(0, None))(
            k_embed, attempt + 1)))[:runs]
        raw_keys = np.where(bad[:, None], folded, raw_keys)
        refits = refits + bad
    params = clustering.fit_clusters_many([z_np[r, boot_np[r]] for r in range(runs)],
                                          cfgs.cluster, np.asarray(seeds)[:runs])
    params = jax.tree.map(lambda *a: np.stack(a), *params)
    labels = np.asarray(_assign_batch(
        jax.tree.map(lambda a: padded(a, cheap), clustering.padded_components(params)),
        padded(z_np, cheap)))[:runs]
    fit = RegionFit(bootstrap=jax.device_put(boot_np), embedding=emb,
                    clusters=jax.device_put(params), cluster_key=cluster_key,
                    refits=refits, method=key)
    return labels, fit


def _fingerprint(*arrays) -> str:
    """A digest of the pool's arrays: stored embeddings are reused for the same pool only."""
    h = hashlib.sha256()
    for a in arrays:
        h.update(str(a.shape).encode())
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def _collapsed(z_boot, cfgs: RegionConfigs) -> bool:
    """A learnt embedding that ignores its input (see RegionConfig.collapse_std)."""
    return bool(z_boot.std(axis=0).max() < cfgs.region.collapse_std
                or len(np.unique(z_boot, axis=0)) < cfgs.n_regions)


def form_regions(key, method: str, object_codes, actions, outcomes,
                 cfgs: RegionConfigs = RegionConfigs()):
    """Regions of one run -> (labels int32 [N], RegionFit). The same as form_regions_batch on
    keys[None], first run."""
    keys = _as_keys(key, batched=False)[None]
    labels, fit = form_regions_batch(keys, method, object_codes, actions, outcomes, cfgs)
    return labels[0], unstack(fit, 0)


def unstack(fit: RegionFit, r: int) -> RegionFit:
    """Run r of a batched RegionFit (sliced on the host: slicing on the device compiles a
    program per leaf shape)."""
    return jax.device_put(jax.tree.map(lambda a: np.asarray(a)[r], fit))


def embed_points(fit: RegionFit, object_codes, actions, outcomes,
                 cfgs: RegionConfigs = RegionConfigs()):
    """The points one run's clusters live in, for every interaction: [N, d] (the 3-D latent for
    LatentIM, scaled features otherwise); None for RandomIM."""
    m = METHODS[fit.method]
    if m.features is None:
        return None
    codes, acts, outs = check_inputs(object_codes, actions, outcomes)
    return np.asarray(_programs(fit.method, cfgs)[1](fit.embedding, codes, acts, outs))


def apply_regions(fit: RegionFit, object_codes, actions, outcomes,
                  cfgs: RegionConfigs = RegionConfigs()):
    """One run's labels [N] recomputed from its RegionFit (any pool with the same features)."""
    if METHODS[fit.method].features is None:
        n = np.asarray(actions).shape[0]
        key = jax.random.wrap_key_data(fit.cluster_key)[None]
        return np.asarray(_random_labels(key, n, np.int32(cfgs.n_regions)))[0]
    z = embed_points(fit, object_codes, actions, outcomes, cfgs)
    return np.asarray(_assign(clustering.padded_components(fit.clusters), z))


@functools.cache
def _batch_labeller(key: str, triplet_cfg: TripletConfig, scale_features: bool):
    with _PROGRAMS_LOCK:
        embed = _compiled(key, triplet_cfg, scale_features)[1]
    return jax.jit(jax.vmap(lambda fit, clusters, codes, actions, outcomes: clustering.assign(
        clusters, embed(fit, codes, actions, outcomes))))


def apply_regions_batch(fits: RegionFit, object_codes, actions, outcomes,
                        cfgs: RegionConfigs = RegionConfigs()):
    """R runs' labels [R, n] at once, each run's own points through its own fit: fits batched
    over runs (as `form_regions_batch` returns them), the points [R, n, d]. Equal to
    `apply_regions` run by run; one compiled program per shape. Not for RandomIM (its labels
    are no function of the points)."""
    if METHODS[fits.method].features is None:
        raise ValueError("RandomIM's labels are random draws, not a function of the points")
    arrays = [np.asarray(a, np.float32) for a in (object_codes, actions, outcomes)]
    if any(a.ndim != 3 for a in arrays) or len({a.shape[:2] for a in arrays}) != 1:
        raise ValueError(f"the points must be [R, n, d] arrays with one R and n, got "
                         f"{[a.shape for a in arrays]}")
    if not all(np.isfinite(a).all() for a in arrays):
        raise ValueError("the points have NaN or inf: drop invalid interactions")
    label = _batch_labeller(fits.method, cfgs.triplet, cfgs.region.scale_features)
    return np.asarray(label(fits.embedding, clustering.padded_components(fits.clusters),
                            *arrays))


# ---------------------------------------------------------------------------------------------
# from the simulated dataset


def dataset_inputs(data, image_codes):
    """The pool of a mjx_sim.dataset.Dataset: its valid rows, with each row's object code.

    image_codes [n_images, 8]: I_enc of each distinct object image (data.images). Returns
    (rows [N] into the dataset, object_codes [N, 8], actions [N, 5], outcomes [N, 5]).
    """
    image_codes = np.asarray(image_codes)
    if image_codes.ndim != 2 or image_codes.shape[0] != len(data.images):
        raise ValueError(f"image_codes must be [{len(data.images)}, d] (one per image), "
                         f"got shape {image_codes.shape}")
    rows = np.flatnonzero(data.valid)
    return (rows, image_codes[data.image_index[rows]].astype(np.float32),
            data.action[rows].astype(np.float32), data.outcome[rows].astype(np.float32))


def standin_image_codes(images, dim: int = 8) -> np.ndarray:
    """A STAND-IN for the CAE's I_enc until it exists: the first `dim` principal components of the
    flattened depth images [n_images, H, W] (centred; scores, not whitened). Not the paper's code.
    """
    x = np.asarray(images, np.float64).reshape(len(images), -1)
    if len(x) < dim:
        raise ValueError(f"need >= {dim} images for a {dim}-D PCA code, got {len(x)}")
    x = x - x.mean(axis=0)
    u, s, vt = np.linalg.svd(x, full_matrices=False)
    comps = vt[:dim]
    comps *= np.where(comps[np.arange(dim), np.argmax(np.abs(comps), axis=1)] < 0, -1, 1)[:, None]
    return (x @ comps.T).astype(np.float32)
