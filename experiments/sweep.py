"""Regenerate the paper: `python -m experiments.sweep --preset {smoke,paper} --out DIR`.

Stages, in order, each reused from DIR when its config is unchanged (and redone otherwise):

  dataset     simulate the interaction grid (mjx_sim)              dataset/dataset.npz
  cae         train the object encoder, encode every image         cae/
  regions     bootstrap + encoder + clusters per run and method    regions/
  explore     the IM loop, vmapped over methods x runs             experiments/<name>/*.npz
  statistics  ANOVA / post-hoc / Kruskal-Wallis / tables           statistics/*.json
  figures     PNG + PDF                                            figures/
  report      summary.json, report.md (ours beside the paper's)

Every file is written atomically and a stage counts as done only once its record is written,
so a killed sweep resumes where it stopped (run the same command again).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np

from experiments import configs as cfg_mod
from experiments import overrides
from experiments.compile_clock import PHASE_NAMES, SLOWEST, CompileClock, CompileTally, working_in
from experiments.explore_batches import ExplorationBatches, key_stream, most_twins
from experiments.store import (
    SweepDir,
    SweepError,
    check_finite,
    device_name,
    flatten,
    read_json,
    read_npz,
    write_json,
    write_npz,
)
from mjx_sim import compile_cache, files, precision, xla_flags
from mjx_sim import physics as physics_mod

# the fidelity report beside the stages on an accelerator gets a quarter of the host's cores
# for its gradient boosting, its OpenMP threads sleeping when idle: with every core and
# OpenMP's spinning wait, the floor and this process's XLA compiles slow each other down
# (floor 264 s against 32 s alone on a 16-core H200 host)
BESIDE_FLOOR_CORE_SHARE = 4
STAGES = ("dataset", "cae", "regions", "explore", "statistics", "figures", "report")


class Sweep(ExplorationBatches):
    """One sweep over DIR; methods are the stages. log: a print-like function. reuse_only:
    read what DIR holds and compute nothing; a dataset, CAE or region stage it lacks (or holds
    for another config) raises SweepError instead of being computed and written there."""

    def __init__(self, preset: cfg_mod.SweepPreset, out: str, progress: bool = True,
                 log=print, dataset_path: str | None = None, reuse_only: bool = False,
                 fidelity_sample: int | None = None, cae_from: tuple[str, ...] = ()):
        self.preset, self.dir, self.progress = preset, SweepDir(out), progress
        # every stage computes at the preset's matmul precision, also one called directly
        # (experiments.routing_sensitivity, a notebook) rather than through run()
        set_precision(preset.matmul_precision)
        self.cae_from = tuple(cae_from)
        self.fidelity_sample = (preset.fidelity_sample if fidelity_sample is None
                                else fidelity_sample)
        self.reuse_only = reuse_only
        self.log = log or (lambda *args, **kwargs: None)
        self.dataset_path = dataset_path
        self.timings: dict = {}
        self._timings_earlier: list | None = None  # timings.json's earlier invocations
        self._running = False  # inside run(): timings.json is written after each stage
        self._timings_lock = threading.Lock()
        self._compile_names: dict = {}  # stage -> {program name: compile seconds}
        # the threads working for stages beside the main thread's (accelerators: the CAE
        # beside the dataset; the fidelity report, and the explorations, beside the later
        # stages): [thread id, stage, perf_counter start, end or None while it works]
        self._beside_log: list[list] = []
        self._beside_lock = threading.Lock()
        self.live_timings: dict = {}  # experiments.live's phases, summed over live variants
        self.live_progress: dict | None = None  # the running (or last) live loop's so far
        self._data = self._codes = self._pool = None
        self._routed: dict = {}
        self._fits: dict = {}  # (region config key, method) -> (labels, RegionFit) in memory
        # trained embeddings by run key: region configs that differ only in their clustering
        # (region counts, k-means) train each run's VAE once (latent.regions.form_regions_batch)
        self._embeddings: dict = {}
        self.live_checkpoint_s = 300.0  # seconds between saves of a live run's loop state
        self.cae_checkpoint_s = 300.0  # seconds between saves of the CAE's training
        # the compiled live loop's steps per scan and rollouts per simulator call
        self.live_scan_steps, self.live_sim_chunk = 25, None
        # the other scorings every frozen-region batch carries: the most twins any of the
        # preset's variants has (`explore_ahead`), so that batches with and without twins
        # run one program
        self._scorings = most_twins(preset.experiments)

    # -- helpers ------------------------------------------------------------------------------

    @property
    def _side_by_side(self) -> bool:
        """Whether a stage runs beside the main thread's now."""
        with self._beside_lock:
            return any(w[3] is None for w in self._beside_log)

    def _enter_beside(self, stage: str) -> None:
        """The calling thread works for `stage`, beside the main thread, from now on."""
        with self._beside_lock:
            self._beside_log.append([threading.get_ident(), stage, time.perf_counter(), None])

    def _exit_beside(self, stage: str) -> None:
        """Every thread working for `stage` beside has stopped."""
        now = time.perf_counter()
        with self._beside_lock:
            for w in self._beside_log:
                if w[1] == stage and w[3] is None:
                    w[3] = now

    @contextlib.contextmanager
    def _timed(self, stage: str, reused: bool = False):
        # a stage that runs beside counts the compiles of the threads working for it; any
        # other stage those of every other thread, at the times they did not work beside
        t0, mark, me = time.perf_counter(), CompileClock.mark(), threading.get_ident()
        yield
        t1 = time.perf_counter()
        with self._beside_lock:
            windows = [tuple(w) for w in self._beside_log]
        mine = next((w[1] for w in windows if w[0] == me and w[3] is None), None)
        if mine is not None:
            compiled = CompileClock.since(mark, keep=lambda thread, at: any(
                w[1] == mine and working_in(w, thread, at) for w in windows))
        else:
            compiled = CompileClock.since(mark, keep=lambda thread, at: not any(
                working_in(w, thread, at) for w in windows))
        side_by_side = any(w[2] <= t1 and (w[3] is None or w[3] >= t0) for w in windows)
        self._record(stage, time.perf_counter() - t0, compiled, reused, side_by_side)

    def _record(self, stage: str, seconds: float, compiled: CompileTally, reused: bool,
                side_by_side: bool) -> None:
        """Adds `seconds` and the compiles `compiled` to the stage's timings."""
        with self._timings_lock:
            entry = self.timings.setdefault(stage, {"seconds": 0.0, "compile_seconds": 0.0,
                                                    "compile_wall_seconds": 0.0,
                                                    "programs": 0, "reused": True})
            entry["seconds"] += seconds
            entry["compile_seconds"] += compiled.seconds
            entry["compile_wall_seconds"] += compiled.wall_seconds
            entry["programs"] += compiled.programs
            phases = entry.setdefault("compile_phases_seconds", dict.fromkeys(PHASE_NAMES, 0.0))
            for phase, seconds in compiled.phases.items():
                phases[phase] += seconds
            entry["cache_hits"] = entry.get("cache_hits", 0) + compiled.cache_hits
            entry["cache_misses"] = entry.get("cache_misses", 0) + compiled.cache_misses
            names = self._compile_names.setdefault(stage, {})
            for name, seconds in compiled.by_name.items():
                names[name] = names.get(name, 0.0) + seconds
            entry["slowest_programs"] = [[name, round(seconds, 2)] for name, seconds in sorted(
                names.items(), key=lambda kv: -kv[1])[:SLOWEST]]
            entry["reused"] = entry["reused"] and reused
            if side_by_side:
                entry["side_by_side"] = True
            peak = peak_device_bytes()
            if peak is not None:  # the process's peak so far (JAX cannot reset it per stage)
                entry["peak_device_bytes"] = peak
            if self._running:  # a killed sweep's timings.json still holds its finished stages
                self._write_timings(complete=False)

    def _compute(self, what: str) -> None:
        """Called before a stage is computed: refused under reuse_only."""
        if self.reuse_only:
            raise SweepError(f"{what} is not in {self.dir.root} for preset "
                             f"{self.preset.name!r}; run the sweep there first")

    def _bar(self, items, desc):
        if not self.progress:
            return items
        from tqdm.auto import tqdm

        return tqdm(items, desc=desc, leave=False)

    # -- stages -------------------------------------------------------------------------------

    def dataset(self):
        """The simulated grid: generated, or read from --dataset, or reused from DIR."""
        from mjx_sim import dataset as ds

        if self._data is not None:
            return self._data
        if self.dataset_path:
            with self._timed("dataset", reused=True):
                self._data = ds.load(self.dataset_path)
            self.log(f"dataset: {len(self._data)} interactions from {self.dataset_path}")
            return self._data
        stage, key = self._dataset_stage()
        path = self.dir.path("dataset", "dataset.npz")
        if self.dir.done("dataset", key):
            with self._timed("dataset", reused=True):
                self._data = ds.load(path)
            self.log(f"dataset: reused {path} ({len(self._data)} interactions)")
            return self._data
        self._compute("the dataset")
        self.dir.forget("dataset")
        t0 = time.perf_counter()
        # a killed sweep simulates only the rows it had not saved yet
        partial = self.dir.path("dataset", "partial")
        with self._timed("dataset"):
            data = ds.generate(stage, progress=self.progress, log=self.log, checkpoint=partial)
            ds.save(data, path)
        self.dir.finish("dataset", key, ["dataset/dataset.npz"], time.perf_counter() - t0,
                        device=data.metadata["device"], timings_s=data.metadata["timings_s"],
                        **{k: data.metadata[k] for k in ("resumed_rows",) if k in data.metadata})
        shutil.rmtree(partial, ignore_errors=True)
        self._data = ds.load(path)  # what later stages see is what the file holds
        return self._data

    def _dataset_stage(self):
        """(the simulation's stage configs, the dataset stage's key)."""
        from mjx_sim import dataset as ds

        stage = overrides.stage_configs(self.preset)
        # the stage's dataset field is the default grid of the same physics (as it always was:
        # the preset's grid is hashed beside it), so that v1 sweeps keep their keys
        return stage, cfg_mod.config_hash(self.preset.dataset, dataclasses.replace(
            stage, dataset=ds.DatasetConfig(physics=self.preset.dataset.physics)))

    @contextlib.contextmanager
    def _cae_beside_dataset(self, cae: bool):
        """Around the dataset stage: where it is to be simulated on an accelerator and the CAE
        follows (`cae`), the CAE trains in a second thread meanwhile on the objects' images,
        rendered first (`mjx_sim.dataset.render_images`): the images need no simulation, and
        the dataset's compiles run on the host while the CAE runs on the device. Checked on
        the way out against the images the dataset holds (a CAE of other images is dropped,
        to be computed again)."""
        import jax

        stage, key = self._dataset_stage()
        if (not cae or jax.default_backend() == "cpu" or self._data is not None
                or self.dataset_path or self.reuse_only or self.dir.done("dataset", key)):
            yield
            return
        from mjx_sim import dataset as ds

        images = ds.render_images(stage)
        with self._beside("cae", lambda: self.cae(images)):
            yield
        if not np.array_equal(self.dataset().images, images):
            self.log("cae: the dataset's images differ from those rendered for the CAE; "
                     "training it again on the dataset's")
            self._codes = None

    @contextlib.contextmanager
    def _beside(self, name: str, work):
        """`work()` in a second thread (named `name`) beside the main thread's stages, each
        side timed with its own thread's compiles (`_timed`). Yields a function that waits for
        it and raises its error; the context waits for it too on the way out, where an error
        of the main thread's wins over its."""
        error: list = []
        started = threading.Event()

        def run():
            self._enter_beside(name)
            started.set()
            try:
                work()
            except BaseException as e:  # noqa: BLE001  (handed to the main thread)
                error.append(e)
            finally:
                self._exit_beside(name)

        thread = threading.Thread(target=run, name=name)
        thread.start()
        started.wait()  # the main thread's stages from here on leave its compiles out

        def done():
            thread.join()
            if error:
                raise error[0]

        try:
            yield done
        except BaseException:
            thread.join()  # its error, if any, gives way to this one
            raise
        done()

    def fidelity(self, own_process: bool = False) -> dict:
        """dataset/fidelity.json and figures/world_*.png: the simulated world's physical
        fidelity (mjx_sim.fidelity); the chaos index re-simulates with the C engine.

        Args:
          own_process: compute the report in a process of its own (`python -m
            mjx_sim.fidelity` on the dataset's file, JAX on the CPU), not in this one: beside
            other stages its Python (scikit-learn's boosting loop, the C engine's dispatch)
            then waits for no other thread's GIL. The same report as in this process.
        """
        from mjx_sim import fidelity

        key = cfg_mod.config_hash(self._dataset_key(), fidelity.FIDELITY_VERSION,
                                  self.fidelity_sample)
        name, path = "fidelity", self.dir.path("dataset", "fidelity.json")
        if self.dir.done(name, key) or self.reuse_only:
            return read_json(path) if os.path.exists(path) else {}
        t0, parts = time.perf_counter(), {}
        with self._timed("fidelity"):
            if own_process:
                report = self._fidelity_in_a_process(parts)
            else:
                report = fidelity.report(self.dataset(), sample=self.fidelity_sample,
                                         engine="c", progress=self.progress, timings=parts)
            write_json(path, report)
            os.makedirs(self.dir.path("figures"), exist_ok=True)
            t1 = time.perf_counter()
            figures = fidelity.plot(self.dataset(), self.dir.path("figures", "world"))
            parts["figures"] = time.perf_counter() - t1
        self.dir.finish(name, key, ["dataset/fidelity.json"]
                        + [os.path.relpath(f, self.dir.root) for f in figures],
                        time.perf_counter() - t0, timings_s=parts)
        self.log("\n".join(fidelity.markdown(report)[:1]))
        return report

    def _fidelity_in_a_process(self, timings: dict) -> dict:
        """The fidelity report of the dataset's file from `python -m mjx_sim.fidelity`."""
        import jax

        self.dataset()  # the file exists from here on
        data_path = self.dataset_path or self.dir.path("dataset", "dataset.npz")
        os.makedirs(self.dir.path("dataset"), exist_ok=True)
        with tempfile.TemporaryDirectory(dir=self.dir.path("dataset"),
                                         prefix="fidelity_") as tmp:
            out, times = os.path.join(tmp, "report.json"), os.path.join(tmp, "timings.json")
            cmd = [sys.executable, "-m", "mjx_sim.fidelity", data_path,
                   "--sample", str(self.fidelity_sample), "--engine", "c", "--out", out,
                   "--timings-out", times, "--floor-threads", str(_beside_floor_threads())]
            matmul = jax.config.jax_default_matmul_precision or "default"
            if matmul in precision.PRECISIONS:  # else (a name only JAX knows) the CLI's default
                cmd += ["--matmul-precision", matmul]
            env = {"OMP_WAIT_POLICY": "PASSIVE", **os.environ, "JAX_PLATFORMS": "cpu"}
            done = subprocess.run(cmd, env=env, capture_output=True, text=True)
            if done.returncode != 0:
                tail = "\n".join(done.stderr.strip().splitlines()[-5:])
                raise SweepError(f"the fidelity report's process failed (exit "
                                 f"{done.returncode}):\n{tail}")
            timings.update(read_json(times))
            return read_json(out)

    def _dataset_key(self) -> str:
        return self.dataset().metadata["checksum"]

    def _images_key(self, images=None) -> str:
        """Digest of the distinct objects' depth images (default: the dataset's), all the CAE
        sees: they are rendered at the objects' nominal poses, so datasets of other physics
        share them (and a CAE)."""
        images = np.ascontiguousarray(self.dataset().images if images is None else images)
        digest = hashlib.sha256(f"{images.dtype}{images.shape}".encode())
        digest.update(images.tobytes())
        return digest.hexdigest()[:16]

    def cae(self, images=None):
        """I_enc of every distinct image [n_images, code_dim]: computed, reused from DIR, or
        copied from a sweep directory in `cae_from` that holds the CAE of the same images and
        config. images: the dataset's distinct images where they are known before it is
        (`_cae_beside_dataset`); default: the dataset's."""
        from latent import cae

        if self._codes is not None:
            return self._codes
        images = self.dataset().images if images is None else images
        key = cfg_mod.config_hash("images", self._images_key(images), self.preset.cae,
                                  self.preset.cae_image_size, self.preset.matmul_precision)
        codes_path = self.dir.path("cae", "codes.npz")
        if self.dir.done("cae", key):
            with self._timed("cae", reused=True):
                self._codes = read_npz(codes_path)["codes"]
            self.log(f"cae: reused {codes_path}")
            return self._codes
        for source in self.cae_from:
            src = SweepDir(source)
            if os.path.abspath(src.root) == os.path.abspath(self.dir.root):
                continue
            record = src.done("cae", key, ["cae/codes.npz"])
            if not record:
                self.log(f"cae: {src.root} holds no CAE of these images and this CAE config")
                continue
            with self._timed("cae", reused=True):
                self._codes = read_npz(src.path("cae", "codes.npz"))["codes"]
                self.dir.forget("cae")
                write_npz(codes_path, {"codes": self._codes})
                # the checkpoint too where the source kept one (live exploration encodes with
                # it); none left of an earlier CAE here either way
                checkpoint = src.path("cae", "checkpoint")
                shutil.rmtree(self.dir.path("cae", "checkpoint"), ignore_errors=True)
                if os.path.isdir(checkpoint):
                    shutil.copytree(checkpoint, self.dir.path("cae", "checkpoint"))
            extra = ({"reconstruction": record["reconstruction"]}
                     if "reconstruction" in record else {})
            self.dir.finish("cae", key, ["cae/codes.npz"], 0.0, copied_from=src.root, **extra)
            self.log(f"cae: codes of the same images copied from {src.root}")
            return self._codes
        self._compute("the CAE")
        self.dir.forget("cae")
        t0 = time.perf_counter()
        with self._timed("cae"):
            images = downsample(images, self.preset.cae_image_size)
            # a killed sweep resumes the training from its last checkpoint (every few minutes)
            training = self.dir.path("cae", "training")
            state, history = cae.fit_cae(images, self.preset.cae, progress=self.progress,
                                         checkpoint=training, checkpoint_s=self.cae_checkpoint_s,
                                         tag=self.preset.matmul_precision, log=self.log)
            codes = np.asarray(cae.encode(state, images), np.float32)
            if not np.isfinite(codes).all():
                raise SweepError("cae: the encoder produced NaN/inf codes (training diverged)")
            write_npz(codes_path, {"codes": codes, "loss": history["loss"]})
            # without Adadelta's accumulators (a third of the size): it is only encoded with
            cae.save_cae(self.dir.path("cae", "checkpoint"), state, overwrite=True,
                         optimizer=False)
            write_json(self.dir.path("cae", "reconstruction.json"), history["final"])
        self.log(f"cae: {len(images)} images, final BCE {history['final']['bce']:.4f} "
                 f"(floor {history['final']['bce_floor']:.4f}), object RMSE "
                 f"{history['final']['object_rmse_m'] * 1e3:.1f} mm")
        self.dir.finish("cae", key, ["cae/codes.npz"], time.perf_counter() - t0,
                        reconstruction=history["final"], resumed_at_epoch=history["resumed_at"])
        shutil.rmtree(training, ignore_errors=True)  # the finished stage's files hold it all
        self._codes = codes
        return codes

    def cae_figure(self) -> str | None:
        """figures/cae_reconstruction.png: the objects' depth images beside the trained CAE's
        reconstructions, from the checkpoint the cae stage saved (None where this directory's
        codes were copied from another sweep, which holds the checkpoint)."""
        from experiments import figures
        from latent import cae

        path = self.dir.path("cae", "checkpoint")
        out = self.dir.path("figures", "cae_reconstruction.png")
        if not os.path.isdir(path):
            return None
        if os.path.exists(out) and os.path.getmtime(out) >= os.path.getmtime(path):
            return out  # drawn from this checkpoint already
        state, _ = cae.load_cae(path)
        data = self.dataset()
        images = downsample(data.images, self.preset.cae_image_size)
        # each image's object: the first interaction showing it
        shown, first = np.unique(data.image_index, return_index=True)
        types = data.metadata["object_types"]
        titles = [f"{types[data.object_type[i]]} "
                  + (f"{np.degrees(data.object_param[i]):.0f}deg"
                     if types[data.object_type[i]] == "cup"
                     else f"r {data.object_param[i] * 100:.1f}cm") for i in first]
        titles = titles if np.array_equal(shown, np.arange(len(images))) else None
        os.makedirs(self.dir.path("figures"), exist_ok=True)
        return figures.cae_reconstructions(state, images, out, titles=titles)

    def pool(self):
        from experiments import pipeline

        if self._pool is None:
            self._pool = pipeline.make_pool(self.dataset(), self.cae())
        return self._pool

    def _regions_key(self, region_cfgs) -> str:
        """The regions stage's key: the dataset, the CAE, the region configs, seed, precision."""
        return cfg_mod.config_hash(self._dataset_key(), self.preset.cae, region_cfgs,
                                   self.preset.seed, self.preset.matmul_precision)

    def regions(self, region_cfgs, method: str, n_runs: int) -> np.ndarray:
        """Labels [n_runs, N] of runs 0..n_runs-1; runs already in DIR are reused, only the
        missing ones computed (run r's regions depend on r alone)."""
        from experiments import pipeline

        key = self._regions_key(region_cfgs)
        name = f"regions/{key}-{method}"
        path = self.dir.path(f"{name}.npz")
        have = np.zeros((0, len(self.pool().rows)), np.int8)
        record = self.dir.done(name, key)
        if record:
            have = read_npz(path)["labels"]
            if len(have) >= n_runs:
                with self._timed("regions", reused=True):
                    pass
                return have[:n_runs]
        self._compute(f"{method}'s regions for {n_runs} runs")
        t0 = time.perf_counter()
        with self._timed("regions"):
            ids = np.arange(len(have), n_runs)
            labels, fit = pipeline.region_labels(pipeline.RunKeys(self.preset.seed), ids,
                                                 method, self.pool(), region_cfgs,
                                                 self._embeddings)
            if not len(have):
                self._fits[key, method] = labels, fit
            labels = np.concatenate([have, labels.astype(np.int8)])
            refits = np.asarray(fit.refits)
            self.dir.forget(name)
            write_npz(path, {"labels": labels})
        batches = _region_batches(record) + [[len(have), n_runs]]
        self.dir.finish(name, key, [f"{name}.npz"], time.perf_counter() - t0, runs=n_runs,
                        refits=int(refits.sum()), batches=batches)
        return labels

    def evaluation_labels(self, variant, method: str) -> np.ndarray:
        """The labels a variant's exploration runs on: its regions, with each run's test rows
        routed by their inputs where the variant says so (`latent.routing`); the explorable
        rows keep their regions."""
        labels = self.regions(variant.regions, method, variant.n_runs)
        if variant.routing is None:
            return labels
        cache_key = (self.variant_key(variant), method)
        if cache_key not in self._routed:
            from experiments import pipeline
            from latent.routing import route_tests

            with self._timed("regions"):
                inputs, _ = pipeline.model_io(variant.explore, *self.pool().scaled)
                self._routed[cache_key] = route_tests(labels, self.tests(variant.n_runs),
                                                      inputs, variant.routing)
        return self._routed[cache_key]

    def region_fit(self, region_cfgs, method: str, n_runs: int):
        """(labels [n_runs, N], RegionFit of runs 0..n_runs-1): from this process's regions
        stage where it fitted them, else fitted again from the run keys (the fits are not
        stored) and checked against the stored labels."""
        from experiments import pipeline

        key = self._regions_key(region_cfgs)
        stored = self.regions(region_cfgs, method, n_runs)
        fitted = self.fitted_regions(region_cfgs, method, n_runs)
        if fitted is not None:
            return fitted
        # in the batches of runs the stage fitted them in: XLA may round a vmapped fit of
        # another batch size differently, and a label near a boundary would change
        record = self.dir.done(f"regions/{key}-{method}", key)
        batches = [b for b in _region_batches(record) if b[0] < n_runs]
        with self._timed("regions"):
            parts = [pipeline.region_labels(pipeline.RunKeys(self.preset.seed),
                                            np.arange(start, stop), method, self.pool(),
                                            region_cfgs, self._embeddings)
                     for start, stop in batches]
        labels = np.concatenate([p[0] for p in parts])[:n_runs]
        fit = parts[0][1] if len(parts) == 1 else _concat_fits([p[1] for p in parts])
        fit = jax_take(fit, n_runs)
        if not np.array_equal(labels, stored):
            differ = labels != stored
            runs = ", ".join(map(str, np.flatnonzero(differ.any(axis=1))))
            raise RuntimeError(
                f"{method}: the recomputed regions differ from the stored ones "
                f"({int(differ.sum())} labels, runs {runs}): regions/{key}-{method} was made "
                f"by other code or another machine, whose rounding moved points across a "
                f"boundary; run this experiment in a new directory (or delete that stage and "
                f"every experiment that used it)")
        self._fits[key, method] = labels, fit
        return labels, fit

    def fitted_regions(self, region_cfgs, method: str, n_runs: int):
        """(labels [n_runs, N], RegionFit) where this process's regions stage fitted them (the
        stored labels, exactly), else None: for callers for whom a refit costs more than it
        is worth."""
        key = self._regions_key(region_cfgs)
        if (key, method) in self._fits and len(self._fits[key, method][0]) >= n_runs:
            labels, fit = self._fits[key, method]
            return labels[:n_runs], jax_take(fit, n_runs)
        return None

    def region_points(self, variant, method: str):
        """(points [R, N, d], clusters) of a variant's runs (None, None for RandomIM): where its
        adaptive regions start. Recomputed from the run keys (the embeddings are not stored);
        the labels they give are checked against the stored ones."""
        from experiments import pipeline

        if variant.routing is not None:
            raise ValueError(f"variant {variant.name}: adaptive regions relabel the test rows "
                             f"by their outcome, which contradicts routing them by their inputs")
        _, fit = self.region_fit(variant.regions, method, variant.n_runs)
        return pipeline.fit_points(fit, self.pool(), variant.regions)

    def tests(self, n_runs: int) -> np.ndarray:
        from experiments import pipeline

        return pipeline.test_masks(pipeline.RunKeys(self.preset.seed), np.arange(n_runs),
                                   len(self.pool().rows), self.preset.test_fraction)

    def variant_key(self, variant) -> str:
        # a live variant's "auto" loop is the compiled scan on an accelerator (other draws)
        scan = () if variant.live is None or _live_loop(variant.live) != "scan" else ("scan",)
        return cfg_mod.config_hash(self._dataset_key(), self.preset.cae,
                                   self.preset.cae_image_size, variant, self.preset.seed,
                                   self.preset.test_fraction, self.preset.matmul_precision,
                                   *scan)

    def explore_live(self, experiment: cfg_mod.Experiment, variant, key: str, name: str) -> dict:
        """One live variant's runs (`experiments.live`), computed and stored as a stage."""
        from experiments import live
        from latent.regions import METHOD_NAMES

        self._compute(f"live exploration {experiment.name}/{variant.name}")
        t0 = time.perf_counter()
        # the loop's state every few minutes, so that a killed sweep resumes mid-run
        saved = self.dir.path(f"{name}.checkpoint-{key}")
        with self._timed("explore"):
            res = live.run_live(self, variant, variant.live, key_stream(experiment, variant),
                                log=self.log,
                                timings=self.live_timings, checkpoint=saved,
                                checkpoint_s=self.live_checkpoint_s,
                                scan_steps=self.live_scan_steps, sim_chunk=self.live_sim_chunk,
                                progress=self._live_progress)
            diverged = check_finite(res, experiment.name, variant.name, self.preset.seed,
                                    self.log)
            self.dir.forget(name)
            write_npz(self.dir.path(f"{name}.npz"), flatten(res))
        took = time.perf_counter() - t0
        self.dir.finish(name, key, [f"{name}.npz"], took, diverged=diverged)
        shutil.rmtree(saved, ignore_errors=True)  # the variant's file holds it all now
        self.log(f"explore {experiment.name}/{variant.name}: " + ", ".join(
            f"{METHOD_NAMES[m]} {np.nanmean(r['mse'][:, -1]):.5f}" for m, r in res.items())
            + f" ({took:.1f} s)")
        return res

    def _live_progress(self, record: dict) -> None:
        """A live loop's record so far (`live.run_live`'s progress) into timings.json, so that
        a sweep stopped mid-run leaves its rate."""
        with self._timings_lock:
            self.live_progress = record
            if self._running:
                self._write_timings(complete=False)

    def _statistics_key(self, experiment: cfg_mod.Experiment) -> str:
        from experiments import analysis

        return cfg_mod.config_hash([self.variant_key(v) for v in experiment.variants],
                                   analysis.ANALYSIS_VERSION)

    def done_statistics(self, experiment: cfg_mod.Experiment) -> dict | None:
        """An experiment's statistics where this directory holds them for the same variants'
        configs (what its explorations would compute again), else None."""
        name = f"statistics/{experiment.name}"
        if not self.dir.done(name, self._statistics_key(experiment)):
            return None
        with self._timed("statistics", reused=True):
            return read_json(self.dir.path(f"{name}.json"))

    def statistics(self, experiment: cfg_mod.Experiment, results: dict) -> dict:
        from experiments import analysis

        done = self.done_statistics(experiment)
        if done is not None:
            return done
        key = self._statistics_key(experiment)
        name = f"statistics/{experiment.name}"
        t0 = time.perf_counter()
        with self._timed("statistics"):
            stats = analysis.analyse(experiment, results, self)
            write_json(self.dir.path(f"{name}.json"), stats)
        self.dir.finish(name, key, [f"{name}.json"], time.perf_counter() - t0)
        return stats

    def run(self, only: str | None = None, until: str = "report") -> dict | None:
        """Every stage up to `until`, for every experiment or those named in `only` (comma
        separated, in the preset's order); returns the summary (None when stopped before the
        report)."""
        self._running = True
        try:
            with files.figure_formats(self.preset.figure_formats):
                return self._run(only, until)
        finally:
            self._running = False

    def _run(self, only: str | None, until: str) -> dict | None:
        from experiments import analysis
        from experiments import report as report_mod

        last = STAGES.index(until)
        set_precision(self.preset.matmul_precision)
        self.dir.claim(self.preset.name, self.preset.seed)
        self.dir.note(overrides=list(self.preset.overrides))
        experiments = selected_experiments(self.preset, only)
        with self._cae_beside_dataset(last >= STAGES.index("cae")):
            self.dataset()
        with self._fidelity_beside() as fidelity_done:
            if last >= STAGES.index("cae"):
                self.cae()
            if last < STAGES.index("explore"):
                return None
            if last == STAGES.index("explore"):  # e.g. a GPU's part, the CPU's to follow
                self.explore_ahead(experiments)
                for e in experiments:
                    self.explore(e)
                fidelity_done()
                self._write_timings()
                return None
            stats = {}
            with self._explorations_beside(experiments) as explored:
                with self._timed("figures"):
                    self.cae_figure()
                for e in experiments:
                    explored(e)
                    results = self.explore(e)
                    stats[e.name] = self.statistics(e, results)
                    with self._timed("figures"):
                        analysis.figures(e, results, stats[e.name], self)
            fidelity_done()  # the report reads it
            with self._timed("report"):
                summary = report_mod.report(self, stats)
        self._write_timings()
        return summary

    @contextlib.contextmanager
    def _fidelity_beside(self):
        """The fidelity report (C MuJoCo and scikit-learn on the host's cores) beside the
        stages that follow the dataset. On an accelerator it runs in a second thread from the
        CAE to the report, since those stages' work is on the device; on a CPU it runs first,
        as they share its cores. Yields a function that waits for it (raising its error); the
        context waits for it too on the way out, so no stage is left half written."""
        import jax

        if jax.default_backend() == "cpu":
            self.fidelity()
            yield lambda: None
            return
        with self._beside("fidelity", lambda: self.fidelity(own_process=True)) as done:
            yield done

    def _write_timings(self, complete: bool = True) -> None:
        """timings.json: this invocation's record on top (rewritten after each stage,
        `complete` once it ends), earlier invocations' (say a GPU explore before this CPU
        statistics run, or a killed one) kept under "earlier", oldest first."""
        path = self.dir.path("timings.json")
        if self._timings_earlier is None:  # this invocation's first write
            self._timings_earlier = []
            if os.path.exists(path):
                try:
                    old = read_json(path)
                    self._timings_earlier = old.pop("earlier", []) + [old]
                except (ValueError, OSError, AttributeError, TypeError):  # torn or foreign
                    self._timings_earlier = []
        write_json(path, {**self.timing_record(), "complete": complete,
                          "earlier": self._timings_earlier})

    def timing_record(self) -> dict:
        import jax

        return {"device": device_name(), "n_devices": jax.device_count(),
                "finished": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                "stages": self.timings, "live_s": self.live_timings or None,
                "live_progress": self.live_progress,
                "dataset_stage_timings_s":
                (self._data.metadata.get("timings_s") if self._data is not None else None)}


def peak_device_bytes() -> int | None:
    """Peak memory in use so far on this process's first device (GPU/TPU allocators report it;
    CPU: None). Its local device: with several processes jax.devices()[0] may be another host's."""
    import jax

    stats = jax.local_devices()[0].memory_stats() or {}
    return stats.get("peak_bytes_in_use")


def set_precision(name: str) -> None:
    """Matmul precision for every stage: "highest" (full float32; on GPUs no TF32) or "default"
    (TF32 allowed on Ampere/Hopper: faster, not bit-comparable with CPU results)."""
    precision.apply(name)


def downsample(images, size: int | None) -> np.ndarray:
    """`latent.cae.downsample`, its error a SweepError."""
    from latent.cae import downsample as block_average

    try:
        return block_average(images, size)
    except ValueError as e:
        raise SweepError(str(e)) from None


def jax_take(tree, n: int):
    """The first n entries of every leaf's leading axis, as device arrays (sliced on the host:
    on the device each leaf's shape compiles a program)."""
    import jax

    return jax.device_put(jax.tree.map(lambda a: np.asarray(a)[:n], tree))


def selected_experiments(preset: cfg_mod.SweepPreset, only: str | None) -> list:
    """The preset's experiments named in `only` (comma separated; None: all), in the preset's
    order; an unknown name raises KeyError naming the preset's experiments."""
    if not only:
        return list(preset.experiments)
    names = [n.strip() for n in only.split(",") if n.strip()]
    for n in names:
        preset.experiment(n)
    return [e for e in preset.experiments if e.name in names]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m experiments.sweep",
        description="Regenerate the paper's experiments, statistics, figures and report. "
                    "Each stage's output in --out is reused when its config is unchanged, so an "
                    "interrupted sweep resumes by running the same command again.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="experiments of the paper preset:\n" + "".join(
            f"  {e.name}: {e.title}\n" for e in cfg_mod.PRESETS["paper"]().experiments)
        + __doc__.split("\n\n")[1])
    p.add_argument("--preset", default="smoke",
                   help=f"one of {', '.join(sorted(cfg_mod.PRESETS))}: smoke runs everything on a "
                        f"2-core CPU in minutes; paper is the full study (GPU)")
    p.add_argument("--out", required=True, help="sweep directory (created; reused on resume)")
    p.add_argument("--only", default=None,
                   help="run these experiments of the preset (comma separated, listed below)")
    p.add_argument("--until", default="report", choices=STAGES,
                   help="stop after this stage (the regions stage runs inside explore)")
    p.add_argument("--dataset", default=None,
                   help="use this dataset .npz instead of simulating (checksum verified)")
    p.add_argument("--cae-from", action="append", default=[], metavar="DIR",
                   help="reuse the CAE of another sweep directory (its codes, and its "
                        "checkpoint where it has one) when it trained this CAE config on the "
                        "same images, e.g. a sweep of another physics variant; repeatable")
    p.add_argument("--seed", type=int, default=None, help="root seed (default: the preset's, 0)")
    p.add_argument("--runs", type=int, default=None,
                   help="override every experiment's runs per method (quick looks)")
    p.add_argument("--train-kernel", default=None, choices=("xla", "fused"),
                   help="how the local models train: xla (default) or fused, one Pallas "
                        "kernel per training call (GPU; im/fused_training.py)")
    precision.add_argument(p, default=None,
                           help_default="the preset's, for every stage; highest: full float32; "
                           "a GPU's default allows TF32, with which --train-kernel fused ran "
                           "121x the sequential reference on an H100")
    p.add_argument("--chunk", type=int, default=None,
                   help="runs per device in each compiled call of the exploration (default: "
                        "the preset's; the paper's: all at once)")
    p.add_argument("--cpu-devices", type=int, default=None, metavar="N",
                   help="split a CPU into N XLA devices, over which the exploration's runs are "
                        "sharded (e.g. the number of cores; with a chunk the results are "
                        "bit-identical for any N)")
    p.add_argument("--live-sim-chunk", type=int, default=None, metavar="N",
                   help="the compiled live loop's rollouts per simulator call of one object type "
                        "(default: a third of a step's kept candidates)")
    p.add_argument("--live-scan-steps", type=int, default=25, metavar="N",
                   help="the compiled live loop's steps per scan, between which it can save a "
                        "checkpoint (default 25)")
    p.add_argument("--distributed", action="store_true",
                   help="call jax.distributed.initialize() first (multi-host; docs/multi_host.md)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--physics", default=None,
                   help="physics variant of the simulated world (mjx_sim.physics: "
                        + ", ".join(v + (" (the default)" if v == physics_mod.DEFAULT else "")
                                    for v in physics_mod.VARIANTS) + ")")
    p.add_argument("--fidelity-sample", type=int, default=None,
                   help="rows re-simulated for the fidelity report's chaos index (0: skip; "
                        "default: the preset's, 512, smoke 96)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="set",
                   help="set any preset or simulation field by dotted path, e.g. "
                        "explore.epsilon=0.5, regions.cluster.method=kmeans, "
                        "scene.table_friction=0.8 (repeatable; experiments/overrides.py)")
    compile_cache.add_arguments(p)
    return p


def resolve_preset(args) -> cfg_mod.SweepPreset:
    try:
        preset = cfg_mod.get_preset(args.preset)
    except KeyError as e:
        raise SweepError(e.args[0]) from None
    changes = {}
    if args.seed is not None:
        changes["seed"] = args.seed
    if args.fidelity_sample is not None and args.fidelity_sample < 0:
        raise SweepError(f"--fidelity-sample must be >= 0, got {args.fidelity_sample}")
    if args.physics is not None:
        from mjx_sim import physics

        if args.physics not in physics.VARIANTS:
            raise SweepError(f"unknown physics {args.physics!r}; choose from "
                             f"{', '.join(physics.VARIANTS)}")
        changes["dataset"] = dataclasses.replace(preset.dataset, physics=args.physics)
    if args.matmul_precision is not None:
        changes["matmul_precision"] = args.matmul_precision
    if args.chunk is not None:
        if args.chunk < 1:
            raise SweepError(f"--chunk must be >= 1, got {args.chunk}")
        changes["chunk"] = args.chunk
    if args.runs is not None:
        if args.runs < 1:
            raise SweepError(f"--runs must be >= 1, got {args.runs}")
        changes["experiments"] = cfg_mod.with_runs(preset, args.runs).experiments
    preset = dataclasses.replace(preset, **changes)
    if args.train_kernel is not None:
        preset = cfg_mod.with_explore(preset, train_kernel=args.train_kernel)
    if args.set:
        try:
            preset = overrides.apply(preset, args.set)
        except overrides.OverrideError as e:
            raise SweepError(str(e)) from None
        if preset.stage_overrides and args.dataset:
            raise SweepError(f"--set {preset.stage_overrides[0][0]}=...: the simulation comes "
                             f"from --dataset {args.dataset}; drop one of the two")
    if args.only is not None:
        try:
            selected_experiments(preset, args.only)
        except KeyError as e:
            raise SweepError(e.args[0]) from None
    return preset


def set_cpu_devices(n: int) -> None:
    """Split the CPU into n XLA devices; before jax's first computation, else a ValueError."""
    import jax

    if n < 1:
        raise ValueError(f"--cpu-devices must be >= 1, got {n}")
    try:
        jax.config.update("jax_num_cpu_devices", n)
    except RuntimeError:
        raise ValueError("--cpu-devices must be set before jax's first computation (in a "
                         "fresh process)") from None


def main(argv=None) -> int:
    xla_flags.set_cpu_flags()  # MJX on a CPU: before jax's first computation
    args = build_parser().parse_args(argv)
    try:
        if args.cpu_devices is not None:
            set_cpu_devices(args.cpu_devices)
        preset = resolve_preset(args)
        compile_cache.from_args(args)
        if args.distributed:  # before anything touches a device: docs/multi_host.md
            from mjx_sim.devices import maybe_initialize_distributed

            maybe_initialize_distributed(True)
        for flag, value in (("--live-sim-chunk", args.live_sim_chunk),
                            ("--live-scan-steps", args.live_scan_steps)):
            if value is not None and value < 1:
                raise SweepError(f"{flag} must be >= 1, got {value}")
        for source in args.cae_from:
            if not SweepDir(source).recorded("cae"):
                raise SweepError(f"--cae-from {source}: no finished CAE stage there "
                                 f"(cae.stage.json)")
        sweep = Sweep(preset, args.out, progress=not args.no_progress,
                      dataset_path=args.dataset, fidelity_sample=args.fidelity_sample,
                      cae_from=tuple(args.cae_from))
        sweep.live_sim_chunk, sweep.live_scan_steps = args.live_sim_chunk, args.live_scan_steps
        t0 = time.perf_counter()
        sweep.run(args.only, args.until)
    except (SweepError, ValueError, KeyError, FileNotFoundError) as e:
        msg = e.args[0] if isinstance(e, KeyError) and e.args else e
        print(f"error: {msg}", file=sys.stderr)
        return 2
    print(f"sweep {preset.name} done in {time.perf_counter() - t0:.1f} s: "
          f"{os.path.join(args.out, 'report.md')}")
    return 0


def _beside_floor_threads() -> int:
    """The fidelity floor's OpenMP threads beside the stages: its share of the process's
    cores (`c_engine.process_cpus`: not the calling thread's, which OpenMP may have pinned)."""
    from mjx_sim import c_engine

    cpus = c_engine.process_cpus()
    cores = len(cpus) if cpus is not None else os.cpu_count() or 1
    return max(1, cores // BESIDE_FLOOR_CORE_SHARE)


def _live_loop(cfg: cfg_mod.LiveConfig) -> str | None:
    """The loop a live variant runs (None: a setting the run will refuse)."""
    from experiments.live import resolve_loop

    try:
        return resolve_loop(cfg)
    except ValueError:
        return None


def _region_batches(record: dict | None) -> list[list[int]]:
    """The [start, stop) batches of runs a regions stage fitted together (a record written
    before batches were kept: one batch of all its runs)."""
    if not record:
        return []
    return [[int(a), int(b)] for a, b in record.get("batches") or [[0, record["runs"]]]]


def _concat_fits(fits):
    """RegionFits of consecutive run batches as one."""
    import jax

    return jax.tree.map(lambda *a: np.concatenate([np.asarray(x) for x in a]), *fits)


if __name__ == "__main__":
    sys.exit(main())
