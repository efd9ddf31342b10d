"""The pool explorations of a sweep, computed in batches: the variants that share a program
(`pipeline.program_config`) run as one batch of runs, a variant that only scores another's runs
its own way (the routed comparison) is scored from them, and on an accelerator the batches run
two at a time beside the sweep's loop over experiments, each program compiled ahead while the
regions are fitted. `ExplorationBatches` is the part of `experiments.sweep.Sweep` that does
this; its stage records, keys and files are the sweep's."""

from __future__ import annotations

import contextlib
import dataclasses
import shutil
import threading
import time

import numpy as np

from experiments import configs as cfg_mod
from experiments.compile_clock import CompileClock, working_in
from experiments.store import check_finite, flatten, read_npz, unflatten, write_npz

# explorations at once on an accelerator: one compiles on the host while the other runs
EXPLORE_THREADS = 2
# threads that compile the batches' programs ahead, on an accelerator, while the regions are
# fitted and the first batches run (a batch then waits for its program instead of compiling)
COMPILE_AHEAD_THREADS = 4
# threads that compile the region fits of the batches ahead (`Sweep._region_fits_ahead`)
REGION_COMPILE_THREADS = 2
# the threads compiling the region fits ahead work beside as this (`_regions_ahead_done`)
REGIONS_AHEAD = "regions ahead"


def stage_name(experiment: cfg_mod.Experiment, variant) -> str:
    return f"experiments/{experiment.name}/{variant.name}"


def key_stream(experiment: cfg_mod.Experiment, variant) -> str:
    """The key stream a variant's runs draw from."""
    return variant.key_stream or f"explore/{experiment.name}/{variant.name}"


@dataclasses.dataclass
class Pending:
    """A pool exploration to compute: its experiment, variant, stage key, and the variants
    that score its runs another way (`Sweep.explore_ahead`)."""

    experiment: cfg_mod.Experiment
    variant: cfg_mod.Variant
    key: str
    twins: list = dataclasses.field(default_factory=list)


def most_twins(experiments) -> int:
    """The most variants that score one variant's runs their own way (`scores_runs_of`)."""
    variants = [(e, v) for e in experiments for v in e.variants]
    twins = [sum(scores_runs_of(e, v, oe, o) for e, v in variants[i + 1:])
             for i, (oe, o) in enumerate(variants)]
    return max(twins, default=0)


def scores_runs_of(experiment, variant, other_experiment, other) -> bool:
    """Whether `variant` makes exactly `other`'s runs (same key stream and configs) and differs
    only in how its test rows are scored (its routing): then only its test rows' labels
    differ, and exploration never samples test rows."""
    if variant.live is not None or other.live is not None or variant.routing == other.routing:
        return False
    if variant.explore.adaptive_regions:  # refits relabel the test rows by their outcome
        return False
    same = dataclasses.replace(variant, name=other.name, label=other.label, value=other.value,
                               routing=other.routing, key_stream=other.key_stream)
    return same == other and key_stream(experiment, variant) == key_stream(other_experiment, other)


class ExplorationBatches:
    """`Sweep.explore` and the batches behind it (this module's docstring); a mixin of
    `experiments.sweep.Sweep`, whose stages, store and pool it uses."""

    def explore(self, experiment: cfg_mod.Experiment) -> dict:
        """{variant name: {method: arrays}} of one experiment, computed or reused.

        Pending variants whose configs differ only in epsilon and n_regions
        (`pipeline.program_config`) run as one batch; each variant's results are still written
        and recorded on their own."""
        from experiments import pipeline

        out, groups = {}, {}
        for v in experiment.variants:
            key = self.variant_key(v)
            if self.dir.done(stage_name(experiment, v), key):
                with self._timed("explore", reused=True):
                    out[v.name] = unflatten(read_npz(self.dir.path(
                        f"{stage_name(experiment, v)}.npz")))
            elif v.live is not None:
                out[v.name] = self.explore_live(experiment, v, key, stage_name(experiment, v))
            else:
                groups.setdefault(pipeline.program_config(v.explore), []).append(
                    Pending(experiment, v, key))
        for pending in self._bar(list(groups.values()), f"explore {experiment.name}"):
            for p, res in zip(pending, self._explore_batch(pending), strict=True):
                out[p.variant.name] = res
        return {v.name: out[v.name] for v in experiment.variants}

    def explore_ahead(self, experiments) -> None:
        """The pending pool explorations of `experiments`, computed before `explore` reads
        them back, together where that saves runs; the same results either way.

        - A variant that repeats another's runs and differs only in how its test rows are
          scored (the routed comparison: main's runs, routed) is not run again: the other's
          runs are scored its way too (`pipeline.ExplorePart.also`).
        - With a chunk (every compiled call the same number of runs), the variants of all the
          experiments that share a program (`pipeline.program_config`) run as one batch, back
          to back in calls of that size, instead of one batch per experiment with its last call
          padded up to the chunk: fewer calls and padded runs (a run's numbers do not depend on
          the runs beside it in a call of a given shape). Without a chunk each experiment keeps
          its own batch: other batch sizes would be other programs, rounding otherwise.
        - Every pending batch is computed here (`_explorations_beside`: on an accelerator two
          at a time, one compiling while the other runs); `explore` then reads them back."""
        with self._explorations_beside(experiments) as explored:
            for e in experiments:
                explored(e)

    def _pending_batches(self, experiments) -> list[list[Pending]]:
        """`explore_ahead`'s batches: the pending pool variants of `experiments`, twins
        attached to the variant whose runs they score, grouped by program (and by experiment
        where the preset has no chunk)."""
        from experiments import pipeline

        pending: list[Pending] = []
        for e in experiments:
            for v in e.variants:
                key = self.variant_key(v)
                if v.live is not None or self.dir.done(stage_name(e, v), key):
                    continue
                original = next((p for p in pending if scores_runs_of(e, v, p.experiment,
                                                                      p.variant)), None)
                if original is not None:
                    original.twins.append(Pending(e, v, key))
                else:
                    pending.append(Pending(e, v, key))
        groups = {}
        for p in pending:
            scope = None if self.preset.chunk is not None else p.experiment.name
            groups.setdefault((scope, pipeline.program_config(p.variant.explore)), []).append(p)
        return list(groups.values())

    @contextlib.contextmanager
    def _explorations_beside(self, experiments):
        """Around the loop over `experiments` that reads back their explorations and computes
        their statistics and figures: the pending batches (`explore_ahead`), computed before
        it on a CPU, and on an accelerator beside it. There every batch's program is compiled
        ahead by threads of its own (`_compile_batch`; its shapes do not need the regions),
        each batch's parts (its variants' regions) are prepared here, one batch after another,
        and each batch is handed as soon as its parts are ready to threads that run two
        batches at a time, each once its program is compiled: the compiles and the host's
        region fits of later batches, then its statistics and figures of the experiments
        already explored, overlap the device's explorations.
        Yields explored(experiment), which waits for the batches that hold its variants
        (raising their error). On an error here or in the loop, the batches not yet started
        are cancelled and the running ones waited for."""
        import jax

        batches = self._pending_batches(experiments)
        if jax.default_backend() == "cpu" or not batches:
            self._explore_batches(batches)
            yield lambda experiment: None
            return
        from concurrent.futures import ThreadPoolExecutor

        self.pool()  # built once, here, not by two threads at once
        workers = ThreadPoolExecutor(EXPLORE_THREADS, thread_name_prefix="explore",
                                     initializer=self._enter_beside, initargs=("explore",))
        compilers = ThreadPoolExecutor(COMPILE_AHEAD_THREADS, thread_name_prefix="explore-ahead",
                                       initializer=self._enter_beside, initargs=("explore",))
        # the region fits' compiles ahead count as the regions stage's (`_record`), once
        region_compilers = ThreadPoolExecutor(
            REGION_COMPILE_THREADS, thread_name_prefix="explore-regions",
            initializer=self._enter_beside, initargs=(REGIONS_AHEAD,))
        regions_mark = CompileClock.mark()
        futures: list = []
        ahead: list = []  # each batch's compile ahead (None: not compiled ahead)
        fits_ahead: list = []  # each batch's region fits' compiles ahead
        first, submitted = threading.Event(), threading.Event()

        def run():  # the explore stage: from its first program or batch handed over to its last
            try:
                first.wait()
                with self._timed("explore"):
                    submitted.wait()
                    for future in self._bar(list(futures), "explore"):
                        future.result()
            finally:
                workers.shutdown(wait=True)
                compilers.shutdown(wait=True, cancel_futures=True)
                self._regions_ahead_done(region_compilers, regions_mark)

        def holds(batch, experiment) -> bool:
            return any(p.experiment.name == experiment.name
                       or any(t.experiment.name == experiment.name for t in p.twins)
                       for p in batch)

        def explored(experiment) -> None:
            for batch, future in zip(batches, futures, strict=True):
                if holds(batch, experiment):
                    future.result()

        with self._beside("explore", run):
            try:
                try:
                    # every batch's program, where its shapes are known before its regions;
                    # batches of one program share its compile
                    compiles: dict = {}
                    for batch, fits in zip(batches, self._region_fits_ahead(batches),
                                           strict=True):
                        fits_ahead.append([region_compilers.submit(self._compile_regions, *fit)
                                           for fit in fits])
                        if batch[0].variant.explore.adaptive_regions:
                            ahead.append(None)
                            continue
                        shapes = self._program_shapes(batch)
                        if shapes not in compiles:
                            compiles[shapes] = compilers.submit(self._compile_batch, batch)
                        ahead.append(compiles[shapes])
                    first.set()
                    for batch, compiling, fitting in zip(batches, ahead, fits_ahead,
                                                         strict=True):
                        # this batch's regions while the batches before it explore, once
                        # their fits are compiled (not compiled twice at once)
                        self._compiled_ahead(fitting, "regions")
                        parts = self._batch_parts(batch)
                        futures.append(workers.submit(self._explore_batch_compiled, compiling,
                                                      batch, parts))
                finally:
                    first.set()
                    submitted.set()
                yield explored
            except BaseException:
                for future in futures + [a for a in ahead if a is not None] + [
                        f for fits in fits_ahead for f in fits]:
                    future.cancel()  # (a compile shared by batches: cancelled once, no matter)
                raise

    def _region_fits_ahead(self, batches: list[list[Pending]]) -> list[list[tuple]]:
        """Per batch, the region fits whose programs its parts will compile (`_batch_parts`
        -> `regions`), as `_compile_regions` arguments (region configs, method, first run,
        stop): the runs not stored nor fitted by an earlier batch, not trained already by an
        embedding of the same settings (`form_regions_batch`'s embeddings), each program
        (`latent.regions.fit_program`) once over all batches."""
        from latent import regions as region_mod

        have: dict = {}  # (regions key, method) -> runs stored or fitted by an earlier batch
        trained: dict = {}  # a learnt embedding's settings -> the runs it has trained
        programs: set = set()
        ahead = []
        for batch in batches:
            fits = []
            for v in [x.variant for p in batch for x in [p, *p.twins]]:
                for method in v.methods:
                    key = self._regions_key(v.regions)
                    if (key, method) not in have:
                        record = self.dir.done(f"regions/{key}-{method}", key)
                        have[key, method] = int(record.get("runs", 0)) if record else 0
                    start = have[key, method]
                    if v.n_runs <= start:
                        continue
                    have[key, method] = v.n_runs
                    runs = set(range(start, v.n_runs))
                    settings = region_mod.embedding_settings(method, v.regions)
                    if settings is not None:
                        done = trained.setdefault(settings, set())
                        if runs <= done:
                            continue
                        done |= runs
                    program = region_mod.fit_program(method, v.regions, len(runs))
                    if program is not None and program not in programs:
                        programs.add(program)
                        fits.append((v.regions, method, start, v.n_runs))
            ahead.append(fits)
        return ahead

    def _compile_regions(self, region_cfgs, method: str, start: int, stop: int) -> None:
        """Compiles the region fit of runs start..stop-1 (`pipeline.region_labels`), before
        the batch that needs it prepares its parts."""
        from experiments import pipeline

        pipeline.region_labels(pipeline.RunKeys(self.preset.seed), np.arange(start, stop),
                               method, self.pool(), region_cfgs, compile_only=True)

    def _compiled_ahead(self, compiling: list, what: str) -> None:
        """Waits for compiles ahead (futures); one that failed is logged, and the batch that
        needs it compiles its program itself (meeting the error, if it is the program's)."""
        from concurrent.futures import CancelledError

        for future in compiling:
            try:
                error = future.exception()
            except CancelledError:  # the sweep is stopping
                continue
            if error is not None and self.log:
                self.log(f"{what}: compiling ahead failed ({type(error).__name__}: {error}); "
                         f"the batch compiles its program itself")

    def _regions_ahead_done(self, region_compilers, mark) -> None:
        """Stops the region fits' compilers and adds their compiles to the regions stage."""
        region_compilers.shutdown(wait=True, cancel_futures=True)
        with self._beside_lock:
            windows = [tuple(w) for w in self._beside_log if w[1] == REGIONS_AHEAD]
        self._exit_beside(REGIONS_AHEAD)
        compiled = CompileClock.since(mark, keep=lambda thread, at: any(
            working_in(w, thread, at) for w in windows))
        if compiled.programs or compiled.seconds:
            self._record("regions", 0.0, compiled, reused=False, side_by_side=True)

    def _program_shapes(self, pending: list[Pending]):
        """The program a batch of frozen regions runs (`pipeline.program_shapes`), from its
        stand-in parts: batches that agree in it share one compile ahead."""
        from experiments import pipeline

        return pipeline.program_shapes(self._stand_in_parts(pending), self.preset.chunk,
                                       self._scorings)

    def _stand_in_parts(self, pending: list[Pending]) -> list:
        """A batch's parts of the shapes its real ones will have (`pipeline.stand_in_part`),
        before its regions are fitted."""
        from experiments import pipeline

        return [pipeline.stand_in_part(p.variant.explore, p.variant.methods,
                                       self.tests(p.variant.n_runs),
                                       key_stream(p.experiment, p.variant), len(p.twins))
                for p in pending]

    def _compile_batch(self, pending: list[Pending]) -> None:
        """Compiles the program `_explore_batch(pending)` will run, from stand-in parts of its
        shapes: before its regions are fitted."""
        from experiments import pipeline

        pipeline.explore_parts(self._stand_in_parts(pending), self.pool(),
                               pipeline.RunKeys(self.preset.seed), self.preset.chunk,
                               scorings=self._scorings, compile_only=True)

    def _explore_batch_compiled(self, compiling, pending: list[Pending], parts: list):
        """`_explore_batch` once the compile ahead of its program (a future, or None) is done
        (`_compiled_ahead`)."""
        self._compiled_ahead([] if compiling is None else [compiling], "explore")
        return self._explore_batch(pending, parts, timed=False)

    def _batch_parts(self, pending: list[Pending]) -> list:
        """The `pipeline.ExplorePart`s of a batch: its variants' region labels (the regions
        stage, computed here where not yet), test rows, key streams and twins' labels."""
        from experiments import pipeline

        return [pipeline.ExplorePart(
            p.variant.explore, self._labels(p.variant), self.tests(p.variant.n_runs),
            key_stream(p.experiment, p.variant),
            {m: self.region_points(p.variant, m) for m in p.variant.methods}
            if p.variant.explore.adaptive_regions else None,
            also=tuple(self._labels(t.variant) for t in p.twins))
            for p in pending]

    def _explore_batches(self, batches: list[list[Pending]]) -> None:
        """Several batches (`_explore_batch`) one after the other, their parts prepared
        first: a CPU's way, as compiling and running share its cores."""
        parts = [self._batch_parts(b) for b in batches]
        for batch, part in zip(self._bar(batches, "explore"), parts, strict=True):
            self._explore_batch(batch, part)

    def _explore_batch(self, pending: list[Pending], parts: list | None = None,
                       timed: bool = True) -> list[dict]:
        """Variants of one program explored as one batch of runs (`pipeline.explore_parts`),
        their twins scored from the same runs; each variant's and twin's results written and
        recorded as its stage. parts: `_batch_parts(pending)` where already made; timed:
        whether this call times itself as the explore stage (not where a caller times several
        at once). Returns each variant's {method: arrays}, in order, then each twin's."""
        from experiments import pipeline
        from latent.regions import METHOD_NAMES

        parts = self._batch_parts(pending) if parts is None else parts
        # explore_parts' result order: the variants, then their twins, each with its original
        done = [(p, None) for p in pending] + [(t, p) for p in pending for t in p.twins]
        names = [stage_name(p.experiment, p.variant).removeprefix("experiments/")
                 for p, _ in done]
        t0, clock = time.perf_counter(), {}
        with self._timed("explore") if timed else contextlib.nullcontext():
            chunks = self.dir.path(f"{stage_name(pending[0].experiment, pending[0].variant)}"
                                   f".chunks-{cfg_mod.config_hash([p.key for p, _ in done])}")
            results = pipeline.explore_parts(
                parts, self.pool(), pipeline.RunKeys(self.preset.seed), self.preset.chunk,
                checkpoint=chunks, log=self.log,
                scorings=0 if pending[0].variant.explore.adaptive_regions else self._scorings,
                clock=clock)
            seconds = (time.perf_counter() - t0) / len(pending)  # shared evenly
            for (p, original), name, res in zip(done, names, results, strict=True):
                diverged = check_finite(res, p.experiment.name, p.variant.name,
                                        self.preset.seed, self.log)
                stage = stage_name(p.experiment, p.variant)
                self.dir.forget(stage)
                write_npz(self.dir.path(f"{stage}.npz"), flatten(res))
                extra = ({"scored_from_runs_of": stage_name(original.experiment,
                                                             original.variant)}
                         if original else {"batched_with": [n for n in names if n != name]})
                self.dir.finish(stage, key=p.key, files=[f"{stage}.npz"],
                                seconds=0.0 if original else seconds, diverged=diverged,
                                batch_clock=clock, **extra)
        shutil.rmtree(chunks, ignore_errors=True)  # the variants' files hold it all now
        took = f"{time.perf_counter() - t0:.1f} s"
        if clock.get("calls"):  # where the batch's time went (restored chunks have none)
            took += (f": {clock['calls']} call{'s' if clock['calls'] > 1 else ''} "
                     f"{clock['call_s']:.1f} s, checkpoints {clock['checkpoint_s']:.1f} s")
        for name, res in zip(names, results, strict=True):
            finals = ", ".join(f"{METHOD_NAMES[m]} {np.nanmean(r['mse'][:, -1]):.5f}"
                               for m, r in res.items())
            self.log(f"explore {name}: {finals}" + ("" if len(done) > 1 else f" ({took})"))
        if len(done) > 1:
            self.log(f"explore: {', '.join(names)} in one batch ({took})")
        return results

    def _labels(self, variant) -> dict:
        return {m: self.evaluation_labels(variant, m) for m in variant.methods}
