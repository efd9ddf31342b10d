"""The sweep's presets: one config object per stage, and the paper's experiments as a registry.

A preset fixes the dataset grid, the CAE, the base region and exploration configs, and the list
of experiments. An experiment is a list of variants; a variant is a set of methods run under one
exploration config and one region config for n_runs runs. Everything is a frozen dataclass so
that a stage's config hashes to a stable key (`config_hash`), which decides whether an earlier
output in the sweep directory can be reused.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json

from im.config import ExplorationConfig
from latent.cae import CAEConfig
from latent.clustering import ClusterConfig
from latent.regions import METHODS, RegionConfig, RegionConfigs
from latent.routing import RoutingConfig
from latent.triplet import TripletConfig
from mjx_sim import files, precision
from mjx_sim.dataset import DatasetConfig

ALL_METHODS = tuple(METHODS)  # the registry's order: latent, object, action, outcome, random
THREE_METHODS = ("latent", "outcome", "random")  # the paper's Appendix sweeps
# jax_default_matmul_precision values a preset may set (highest: full float32; a GPU's default
# allows TF32)
MATMUL_PRECISIONS = precision.PRECISIONS


@dataclasses.dataclass(frozen=True)
class LiveConfig:
    """Live exploration (`experiments.live`): proposals, candidates drawn per run and proposal
    round; rounds, proposal rounds per step at most (a region that gets fewer than kappa
    candidates in them learns from fewer that step); neighbours, k of the routing k-NN (as
    latent.routing.RoutingConfig); engine, what simulates the kept candidates: "c" (C MuJoCo,
    a model compiled per size), "mjx" (one jitted program per object type for every size,
    `mjx_sim.sizing`) or "auto" (mjx on an accelerator, else c), as the dataset stage's; loop,
    how a step runs: "host" (the host drives it, the simulator and the CAE between two jitted
    halves), "scan" (the whole step compiled, MJX inside: `experiments.live_scan`; its
    proposals are other draws of the same distribution) or "auto" (scan with the mjx engine,
    else host); objects, distinct objects among a run's proposals of one round: 0, each
    candidate its own; o in [1, proposals], candidate j takes the object of candidate j % o
    (`mjx_sim.candidates.share_objects`), its action its own, so a round renders and encodes
    o objects instead of `proposals` (the CAE sets the live loop's cost at the paper's width:
    docs/performance.md); object_levels: 0, each candidate's object value (radius, cup yaw)
    drawn anywhere in its range and rendered and encoded as drawn; L >= 2, drawn on one of L
    levels of the range (the midpoints of L equal bins: at 4,096 a radius step of 15 um at
    most, a yaw step of 0.09 degrees), whose codes are rendered and encoded once before the
    loop (`experiments.live.object_code_table`): a step then renders and encodes nothing."""

    proposals: int = 64
    rounds: int = 4
    neighbours: int = 15
    engine: str = dataclasses.field(default="auto", metadata={"omit_when_default": True})
    loop: str = dataclasses.field(default="auto", metadata={"omit_when_default": True})
    objects: int = dataclasses.field(default=0, metadata={"omit_when_default": True})
    object_levels: int = dataclasses.field(default=0, metadata={"omit_when_default": True})

    def __post_init__(self):
        for name in ("proposals", "rounds", "neighbours"):
            if getattr(self, name) < 1:
                raise ValueError(f"LiveConfig.{name} must be >= 1, got {getattr(self, name)}")
        if not 0 <= self.objects <= self.proposals:
            raise ValueError(f"LiveConfig.objects must be in [0, proposals = {self.proposals}], "
                             f"got {self.objects}")
        if self.object_levels < 0 or self.object_levels == 1:
            raise ValueError(f"LiveConfig.object_levels must be 0 (continuous) or >= 2, got "
                             f"{self.object_levels}")
        if self.engine not in ("auto", "c", "mjx"):
            raise ValueError(f"LiveConfig.engine must be 'auto', 'c' or 'mjx', got "
                             f"{self.engine!r}")
        if self.loop not in ("auto", "host", "scan"):
            raise ValueError(f"LiveConfig.loop must be 'auto', 'host' or 'scan', got "
                             f"{self.loop!r}")

    @property
    def objects_per_round(self) -> int:
        """Objects a run renders and encodes per proposal round."""
        return self.objects or self.proposals


@dataclasses.dataclass(frozen=True)
class Variant:
    """One row of an experiment. name: file-safe id; label: what tables and plots call it;
    value: the swept value (epsilon, region count, ...) where there is one.

    routing: None scores each test point with its own region's model (the paper's eqs. 3-4);
    a RoutingConfig with the model of the region its inputs are routed to (`latent.routing`).
    key_stream: None draws the runs' keys from the variant's own stream; another variant's
    stream ("explore/<experiment>/<variant>") repeats that variant's runs, so that two variants
    differing only in how they are scored explore identically. live: None explores the
    simulated pool (the paper); a LiveConfig acts in the simulator at every step
    (`experiments.live`). These fields are left out of the hash while at their defaults, so
    variants stored before they existed keep their keys."""

    name: str
    label: str
    methods: tuple[str, ...]
    n_runs: int
    explore: ExplorationConfig
    regions: RegionConfigs
    value: float | None = None
    routing: RoutingConfig | None = dataclasses.field(
        default=None, metadata={"omit_when_default": True})
    key_stream: str | None = dataclasses.field(default=None,
                                               metadata={"omit_when_default": True})
    live: LiveConfig | None = dataclasses.field(default=None,
                                                metadata={"omit_when_default": True})

    def __post_init__(self):
        if self.n_runs < 1:
            raise ValueError(f"variant {self.name}: n_runs must be >= 1, got {self.n_runs}")
        unknown = [m for m in self.methods if m not in METHODS]
        if unknown or not self.methods:
            raise ValueError(f"variant {self.name}: unknown methods {unknown}; choose from "
                             f"{', '.join(METHODS)}")
        if self.regions.n_regions != self.explore.n_regions:
            raise ValueError(f"variant {self.name}: the region stage makes "
                             f"{self.regions.n_regions} regions, the exploration expects "
                             f"{self.explore.n_regions}")


ANALYSES = ("per_step", "regions", "region_mean", "routing", "window", "adaptation", "live")
FIGURES = ("curves", "sweep", "bars")


@dataclasses.dataclass(frozen=True)
class Experiment:
    """name: id used by --only and in file names; title: for reports; paper: where it is in
    the paper. What `experiments.analysis` does with it (beyond each variant's final-MSE table
    and its tests) is declared here, not decided by its name:

    analyses: "per_step" (the tests at every step, Fig. 4b), "regions" (the regions read against
      the paper's categories, LatentIM's learning progress by category and the exploration
      order, Section V-C, with their figures), "region_mean" (what the regions alone explain),
      "routing" (the share of test rows routed to their own region), "window" (the adaptive
      learning-progress window over the steps, with its figure), "adaptation" (adaptive
      regions: their number, splits and relabelled shares over the steps, with a figure),
      "live" (live against pool exploration: candidates kept, routing against filing, the
      routed final MSE, and the MSE against the interactions learnt from, with a figure);
    figure: "curves" (the weighted MSE over the steps, titled `figure_title`), "sweep" (the
      final MSE against the variants' values, on an axis named `axis`) or "bars" (the final MSE
      per variant);
    paper_numbers: the name of `experiments.paper_numbers`' table to print beside ours, and
      paper_by: how a variant finds its row there: None (the table is the row), "value" (the
      variant's value) or "name" (the variant's name).
    None of these enter a stage's hash: changing them redraws, it does not recompute."""

    name: str
    title: str
    paper: str
    variants: tuple[Variant, ...]
    analyses: tuple[str, ...] = ()
    figure: str | None = None
    figure_title: str = ""
    axis: str = ""
    paper_numbers: str | None = None
    paper_by: str | None = None

    def __post_init__(self):
        unknown = set(self.analyses) - set(ANALYSES)
        if unknown:
            raise ValueError(f"experiment {self.name}: unknown analyses {sorted(unknown)}; "
                             f"choose from {', '.join(ANALYSES)}")
        if self.figure not in (None, *FIGURES):
            raise ValueError(f"experiment {self.name}: unknown figure {self.figure!r}; "
                             f"choose from {', '.join(FIGURES)}")
        if self.paper_by not in (None, "value", "name"):
            raise ValueError(f"experiment {self.name}: paper_by must be None, 'value' or "
                             f"'name', got {self.paper_by!r}")

    def paper_row(self, variant_name: str, value) -> dict | None:
        """The paper's numbers for one variant ({method: mean or (mean, std)}), or None."""
        from experiments import paper_numbers

        if self.paper_numbers is None:
            return None
        table = getattr(paper_numbers, self.paper_numbers)
        if self.paper_by is None:
            return table
        return table.get(value if self.paper_by == "value" else variant_name)


@dataclasses.dataclass(frozen=True)
class SweepPreset:
    """Every stage's config.

    dataset: the simulated grid (mjx_sim). cae: the object encoder; cae_image_size: images are
    block-averaged down to this side before the CAE (None: as rendered; the smoke preset uses
    small images so that the CAE trains in seconds on a CPU). test_fraction: share of the pool
    each run holds out for the weighted MSE. chunk: runs per device in each compiled call of the
    exploration (None: all runs of a batch at once; a number: every call that many runs per
    device, smaller batches padded up to it, so that the experiments' batches of one program
    share one compile and results do not depend on the device count). seed:
    the root of every key. matmul_precision: JAX's
    default matmul precision for the whole sweep: "highest" (full float32, also on GPUs, whose
    default would use TF32 for float32 matmuls) or "default"; part of every stage's hash.
    overrides: the `--set key=value` assignments made to this preset, in order (a record: they
    are applied to the fields already, see experiments.overrides); stage_overrides: those of
    them that set the simulation's stage configs (scene, action, rollout, camera), applied by
    `overrides.stage_configs` when the dataset is made. fidelity_sample: rows the fidelity
    report's chaos index re-simulates twice (0: skip it). figure_formats: the files each
    figure is written as (png always; pdf for a paper's figures).
    """

    name: str
    dataset: DatasetConfig
    cae: CAEConfig
    regions: RegionConfigs
    explore: ExplorationConfig
    experiments: tuple[Experiment, ...]
    cae_image_size: int | None = None
    test_fraction: float = 0.2
    chunk: int | None = None
    seed: int = 0
    matmul_precision: str = "highest"
    overrides: tuple[str, ...] = ()
    stage_overrides: tuple[tuple[str, str], ...] = ()
    fidelity_sample: int = 512
    figure_formats: tuple[str, ...] = files.DEFAULT_FIGURE_FORMATS

    def __post_init__(self):
        files.check_figure_formats(self.figure_formats)
        if self.fidelity_sample < 0:
            raise ValueError(f"fidelity_sample must be >= 0, got {self.fidelity_sample}")
        if self.matmul_precision not in MATMUL_PRECISIONS:
            raise ValueError(f"matmul_precision must be one of {MATMUL_PRECISIONS}, got "
                             f"{self.matmul_precision!r}")
        if not 0.0 < self.test_fraction < 1.0:
            raise ValueError(f"test_fraction must be in (0, 1), got {self.test_fraction}")
        names = [e.name for e in self.experiments]
        if len(set(names)) != len(names):
            raise ValueError(f"experiment names repeat: {names}")
        if self.chunk is not None and self.chunk < 1:
            raise ValueError(f"chunk must be None or >= 1, got {self.chunk}")

    def experiment(self, name: str) -> Experiment:
        for e in self.experiments:
            if e.name == name:
                return e
        raise KeyError(f"unknown experiment {name!r}; this preset has "
                       f"{', '.join(e.name for e in self.experiments)}")


@dataclasses.dataclass(frozen=True)
class RunCounts:
    """Runs per method in each experiment (paper: 40 main, 30 for the sweeps and the inverse
    model, 10 per component row) and the values swept."""

    main: int = 40
    epsilon: int = 30
    regions: int = 30
    inverse: int = 30
    components: int = 10
    epsilons: tuple[float, ...] = (0.0, 0.5, 0.7, 1.0)
    region_counts: tuple[int, ...] = (2, 3, 4, 5, 6, 7)
    auto_theta: int = 30
    thetas: tuple[int, ...] = (4, 16, 64)  # fixed windows; the adaptive one spans their range
    adaptive_regions: int = 30
    live: int = 40


def with_regions(explore: ExplorationConfig, regions: RegionConfigs, n: int):
    """The two configs with n regions."""
    return (dataclasses.replace(explore, n_regions=n),
            dataclasses.replace(regions, cluster=dataclasses.replace(regions.cluster,
                                                                     n_regions=n)))


def paper_experiments(explore: ExplorationConfig, regions: RegionConfigs,
                      runs: RunCounts = RunCounts()) -> tuple[Experiment, ...]:
    """The paper's main comparison and its Appendix, around base configs."""

    def variant(name, label, methods, n_runs, value=None, explore=explore, regions=regions):
        return Variant(name, label, methods, n_runs, explore, regions, value)

    def triplet(**kw):
        return dataclasses.replace(regions, triplet=dataclasses.replace(regions.triplet, **kw))

    main = Experiment("main", "Comparison of the five region methods", "Fig. 4, Section V-B",
                      (variant("main", "VAE / GMM / ReLU", ALL_METHODS, runs.main),),
                      analyses=("per_step", "regions", "region_mean"), figure="curves",
                      figure_title="Weighted MSE, forward model", paper_numbers="MAIN")
    epsilon = Experiment(
        "epsilon", "Effect of epsilon", "Appendix, Table I",
        tuple(variant(f"eps_{e:g}", f"epsilon = {e:g}", THREE_METHODS, runs.epsilon, e,
                      explore=dataclasses.replace(explore, epsilon=e))
              for e in runs.epsilons),
        figure="sweep", axis="epsilon", paper_numbers="EPSILON", paper_by="value")
    counts = []
    for n in runs.region_counts:
        ex, rg = with_regions(explore, regions, n)
        counts.append(variant(f"regions_{n}", f"{n} regions", THREE_METHODS, runs.regions, n,
                              explore=ex, regions=rg))
    region_count = Experiment("regions", "Effect of the number of regions",
                              "Appendix, Table II", tuple(counts), figure="sweep",
                              axis="regions", paper_numbers="REGIONS", paper_by="value")
    inverse = Experiment("inverse", "Inverse models ([I_enc, O] -> A)", "Appendix, Fig. 8",
                         (variant("inverse", "inverse model", ALL_METHODS, runs.inverse,
                                  explore=dataclasses.replace(explore, model="inverse")),),
                         figure="curves",
                         figure_title="Weighted MSE, inverse model ([I_enc, O] -> A)",
                         paper_numbers="INVERSE")
    components = Experiment("components", "Other implementations of the components",
                            "Appendix, Table III", (
        variant("pca", "PCA / GMM / ReLU", ALL_METHODS, runs.components,
                regions=triplet(encoder="pca")),
        variant("ae", "AE / GMM / ReLU", ALL_METHODS, runs.components,
                regions=triplet(encoder="ae")),
        variant("linear", "VAE / GMM / linear", ALL_METHODS, runs.components,
                explore=dataclasses.replace(explore, activation="linear")),
        variant("kmeans", "VAE / k-means / ReLU", ALL_METHODS, runs.components,
                regions=dataclasses.replace(regions, cluster=dataclasses.replace(
                    regions.cluster, method="kmeans"))),
    ), figure="bars", paper_numbers="COMPONENTS", paper_by="name")
    # ours, not the paper's: main's runs again, each test point scored by the model of the
    # region its inputs route to instead of its own region (which may be cut by its outcome)
    routed = Experiment(
        "routed", "Main comparison, test points routed by their inputs (not in the paper)",
        "ours; cf. Fig. 4", (Variant("main", "VAE / GMM / ReLU, routed", ALL_METHODS, runs.main,
                                     explore, regions, routing=RoutingConfig(),
                                     key_stream="explore/main/main"),),
        analyses=("region_mean", "routing"), figure="curves",
        figure_title="Weighted MSE, forward model, test points routed by their inputs")
    # ours, not the paper's: the learning-progress window chosen as the run goes (its future
    # work, after Schillaci et al. 2020) against fixed windows
    lo, hi = min(runs.thetas), max(runs.thetas)
    auto_theta = Experiment(
        "auto_theta", "Adaptive learning-progress window against fixed ones (not in the paper)",
        "ours; cf. Section III-D", tuple(
            variant(f"theta_{t}", f"theta = {t}", THREE_METHODS, runs.auto_theta, t,
                    explore=dataclasses.replace(explore, theta=t)) for t in runs.thetas) + (
            variant("theta_adaptive", f"adaptive theta in [{lo}, {hi}]", THREE_METHODS,
                    runs.auto_theta, explore=dataclasses.replace(
                        explore, theta=min(max(explore.theta, lo), hi), theta_mode="adaptive",
                        theta_min=lo, theta_max=hi)),),
        analyses=("window",), figure="bars")
    # ours, not the paper's: regions refitted and split as the run goes (its future work,
    # "assimilation and accommodation of regions") against the frozen bootstrap regions
    adaptive = Experiment(
        "adaptive_regions", "Regions that adapt during exploration against frozen ones "
        "(not in the paper)", "ours; cf. Section VI", (
            # one key stream: a run of either variant draws the same until the first refit
            Variant("frozen", "frozen regions", ALL_METHODS, runs.adaptive_regions, explore,
                    regions, key_stream="explore/adaptive_regions"),
            Variant("adaptive", "refitted and split regions", ALL_METHODS,
                    runs.adaptive_regions, adaptive_regions(explore), regions,
                    key_stream="explore/adaptive_regions")),
        analyses=("adaptation",), figure="bars")
    return (main, epsilon, region_count, inverse, components, routed, auto_theta, adaptive)


def live_experiment(explore: ExplorationConfig, regions: RegionConfigs, n_runs: int,
                    live: LiveConfig | None = None) -> Experiment:
    """ours, not the paper's (its future work): the five methods exploring the simulator live
    against the same runs exploring the pool, from one key stream."""
    live = live or LiveConfig(proposals=4 * explore.k)
    stream = "explore/live"
    return Experiment(
        "live", "Live exploration in the simulator against the pool (not in the paper)",
        "ours; cf. Section VI", (
            Variant("pool", "pool (simulated beforehand)", ALL_METHODS, n_runs, explore,
                    regions, key_stream=stream),
            Variant("live", "live (simulated at each step)", ALL_METHODS, n_runs, explore,
                    regions, key_stream=stream, live=live)),
        analyses=("live",), figure="bars")


def adaptive_regions(explore: ExplorationConfig) -> ExplorationConfig:
    """The adaptive-regions variant of a config: a refit every eighth of the steps (every 50 of
    the paper's 400), a split needing twice a region's initial set (at most 64 points)."""
    return dataclasses.replace(explore, regions_mode="adaptive",
                               refit_period=max(explore.steps // 8, 2),
                               split_min_points=min(64, 2 * explore.initial_samples))


# the paper preset's live objects: 4,096 levels of each range, encoded once before the loop
# (at the paper's width an encoding is 10.3 GFLOP; proposals would need some 25,000 a step)
PAPER_OBJECT_LEVELS = 4096
# the smoke preset's: 64 levels (radius steps under 1 mm, yaw steps of 5.6 degrees), whose table
# takes 2 s to render and encode on 2 CPU cores, against 11 s of in-loop rendering
SMOKE_OBJECT_LEVELS = 64


def _paper() -> SweepPreset:
    explore, regions = ExplorationConfig(), RegionConfigs()
    runs = RunCounts()
    live = LiveConfig(proposals=4 * explore.k, object_levels=PAPER_OBJECT_LEVELS)
    return SweepPreset(name="paper", dataset=DatasetConfig(), cae=CAEConfig(), regions=regions,
                       explore=explore, experiments=paper_experiments(explore, regions, runs)
                       + (live_experiment(explore, regions, runs.live, live),))


def _smoke() -> SweepPreset:
    """Every experiment end to end on a 2-core CPU in minutes: a 288-interaction grid, a narrow
    CAE on 32x32 images, tiny local models, 2-3 runs and 12 steps."""
    # few rows per region: a larger step size and more epochs than the paper's, so that the
    # tiny models learn something in 12 steps (with Adam at 1e-3 and 2 epochs they barely move)
    explore = ExplorationConfig(steps=12, k=4, initial_samples=8, hidden=32, theta=3,
                                batch_size=16, epochs=10, initial_epochs=20, learning_rate=1e-2)
    regions = RegionConfigs(region=RegionConfig(bootstrap_size=120),
                            triplet=TripletConfig(epochs=60), cluster=ClusterConfig())
    runs = RunCounts(main=3, epsilon=2, regions=2, inverse=2, components=2,
                     epsilons=(0.0, 1.0), region_counts=(3, 5), auto_theta=2, thetas=(1, 3, 6),
                     adaptive_regions=2)
    return SweepPreset(
        name="smoke",
        dataset=DatasetConfig(n_object_values=2, n_path_radii=2, n_directions=8, batch_size=288),
        cae=CAEConfig(channels=(8, 8, 8, 8, 8), image_size=32, epochs=40, batch_size=8),
        cae_image_size=32, regions=regions, explore=explore,
        experiments=paper_experiments(explore, regions, runs)
        + (live_experiment(explore, regions, 1, LiveConfig(proposals=4 * explore.k,
                                                           object_levels=SMOKE_OBJECT_LEVELS)),),
        # 16 runs a call: main, routed, epsilon, regions (padded to 5), PCA / AE / k-means and
        # the LP windows share one compiled scan (compile dominates on a CPU)
        chunk=16,
        # a third of the 288 rows: C MuJoCo re-simulates each twice, seconds on a CPU
        fidelity_sample=96,
        # a quick look: PNGs only (the PDFs took 3.2 s of the figures' 11 s on 2 cores)
        figure_formats=("png",))


def _tiny() -> SweepPreset:
    """Seconds on a CPU, for tests: a 72-interaction grid, 3 regions, 4 steps, the main
    comparison, one epsilon variant and the routed comparison."""
    explore = ExplorationConfig(steps=4, k=2, initial_samples=4, hidden=8, theta=2,
                                batch_size=8, epochs=1, initial_epochs=1, n_regions=3)
    regions = RegionConfigs(region=RegionConfig(bootstrap_size=40),
                            triplet=TripletConfig(epochs=10), cluster=ClusterConfig(n_regions=3))
    runs = RunCounts(main=2, epsilon=2, epsilons=(1.0,), live=2)
    every = {e.name: e for e in paper_experiments(explore, regions, runs)}
    main, epsilon, routed = every["main"], every["epsilon"], every["routed"]
    return SweepPreset(
        name="tiny",
        dataset=DatasetConfig(n_object_values=2, n_path_radii=1, n_directions=4, batch_size=72,
                              engine="c"),
        cae=CAEConfig(channels=(4, 4, 8), image_size=8, epochs=3, batch_size=8),
        cae_image_size=8, regions=regions, explore=explore,
        experiments=(main, epsilon, routed, live_experiment(explore, regions, runs.live)),
        # 2 runs a call: main and epsilon share one compiled scan (bit-identical to unchunked)
        chunk=2, figure_formats=("png",))


PRESETS = {"tiny": _tiny, "smoke": _smoke, "paper": _paper}


def with_runs(preset: SweepPreset, n_runs: int) -> SweepPreset:
    """The preset with every experiment's variants at n_runs runs per method."""
    return dataclasses.replace(preset, experiments=tuple(
        dataclasses.replace(e, variants=tuple(dataclasses.replace(v, n_runs=n_runs)
                                              for v in e.variants))
        for e in preset.experiments))


def with_explore(preset: SweepPreset, **changes) -> SweepPreset:
    """The preset with `changes` made to its ExplorationConfig and every variant's (e.g.
    train_kernel="fused" for the fused GPU training kernel)."""
    return dataclasses.replace(
        preset, explore=dataclasses.replace(preset.explore, **changes),
        experiments=tuple(dataclasses.replace(e, variants=tuple(
            dataclasses.replace(v, explore=dataclasses.replace(v.explore, **changes))
            for v in e.variants)) for e in preset.experiments))


def _dataclass_or_str(obj):
    """json.dumps fallback: dataclasses inside lists (e.g. a list of variants) as dicts."""
    return dataclasses.asdict(obj) if dataclasses.is_dataclass(obj) else str(obj)


def get_preset(name: str) -> SweepPreset:
    if name not in PRESETS:
        raise KeyError(f"unknown preset {name!r}; choose from {', '.join(sorted(PRESETS))}")
    return PRESETS[name]()


def _hashed_fields(obj):
    """Like dataclasses.asdict, but without fields marked metadata={"result_neutral": True}
    (execution knobs that cannot change results), so that adding or changing one keeps every
    stored result reusable, and without fields marked {"omit_when_default": True} while they
    hold their default (fields added later whose default keeps the old behaviour), nor those
    marked {"omit_when": value} while they hold that value (a field added later with a new
    default, whose old behaviour is that value)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: _hashed_fields(getattr(obj, f.name)) for f in dataclasses.fields(obj)
                if not f.metadata.get("result_neutral") and not (
                    f.metadata.get("omit_when_default") and getattr(obj, f.name) == f.default)
                and not ("omit_when" in f.metadata
                         and getattr(obj, f.name) == f.metadata["omit_when"])}
    if isinstance(obj, (list, tuple)):
        return [_hashed_fields(x) for x in obj]
    if isinstance(obj, dict):
        return {k: _hashed_fields(v) for k, v in obj.items()}
    return obj


def config_hash(*parts) -> str:
    """A stable short hash of configs (dataclasses, nested or in lists, dicts, scalars);
    result-neutral fields (`_hashed_fields`) are left out."""
    text = json.dumps(_hashed_fields(list(parts)), sort_keys=True, default=_dataclass_or_str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]
