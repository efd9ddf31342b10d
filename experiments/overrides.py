"""`--set key=value`: any field of a preset or of the simulation's stage configs, by dotted path.

    explore.epsilon=0.5          the preset's ExplorationConfig and every variant's
    regions.cluster.method=kmeans
    dataset.n_directions=24      the simulated grid
    scene.table_friction=0.8     the simulation (scene, action, rollout, camera) of the dataset's
                                 physics variant; the dataset's physics name becomes "<name>+custom"
    test_fraction=0.25
    live.engine=mjx              every live variant's LiveConfig (experiments.configs)
    routing.levels=0             every routed variant's RoutingConfig (latent.routing)
    runs.live=8                  runs per method of every variant of one experiment

A variant that sets a field itself (a component row's encoder: its value differs from the
preset's) or is a row of a sweep over it (the epsilon sweep's epsilon, the region-count sweep's
n_regions) keeps its own value; every other variant takes the new one. Values are parsed by
the field's type: int, float, str, bool (true/false), None (none), tuples as JSON lists or
comma-separated. Validation is the dataclasses' own (`__post_init__`).
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing

STAGE_ROOTS = ("scene", "action", "rollout", "camera")
# a variant's own sub-configs (None where it has none), each set in every variant that has it
SUB_CONFIG_ROOTS = ("live", "routing")
RUNS_ROOT = "runs"  # runs.<experiment>=N: each of its variants' n_runs


class OverrideError(ValueError):
    """A bad `--set`: one line naming the key and what is wrong."""


def _hints(cls) -> dict:
    return typing.get_type_hints(cls)


def _parse(text: str, hint, key: str):
    """`text` as a value of type `hint`."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if text.lower() in ("none", "null") and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        errors = []
        for a in inner:
            try:
                return _parse(text, a, key)
            except OverrideError as e:
                errors.append(str(e))
        raise OverrideError(errors[0] if errors else f"{key}: cannot parse {text!r}")
    if hint is bool:
        if text.lower() in ("true", "1", "yes"):
            return True
        if text.lower() in ("false", "0", "no"):
            return False
        raise OverrideError(f"{key}: expected true or false, got {text!r}")
    if hint in (int, float):
        try:
            value = json.loads(text)
        except ValueError:
            value = None
        if isinstance(value, bool) or not isinstance(value, (int, float)) or (
                hint is int and not isinstance(value, int)):
            raise OverrideError(f"{key}: expected {hint.__name__}, got {text!r}")
        return hint(value)
    if hint is str:
        return text
    if origin is tuple:
        try:
            items = json.loads(text)
        except ValueError:
            items = [t.strip() for t in text.split(",") if t.strip()]
        if not isinstance(items, list):
            items = [items]
        if len(args) == 2 and args[1] is Ellipsis:
            args = (args[0],) * len(items)
        elif len(args) != len(items):
            raise OverrideError(f"{key}: expected {len(args)} values, got {len(items)}")
        return tuple(_parse(x if isinstance(x, str) else json.dumps(x), a, key)
                     for x, a in zip(items, args, strict=True))
    raise OverrideError(f"{key}: a field of type {hint} cannot be set from the command line")


def _field_hint(obj, name: str, prefix: str):
    """The type hint of field `name` of dataclass instance `obj`; OverrideError naming the
    valid fields when there is none."""
    names = [f.name for f in dataclasses.fields(obj)]
    if name not in names:
        where = prefix.rstrip(".") or "the top level"
        raise OverrideError(f"unknown key {prefix + name!r}; valid keys at {where}: "
                            f"{', '.join(names)}")
    return _hints(type(obj))[name]


def _set(obj, path: list[str], text: str, prefix: str = ""):
    """A copy of dataclass `obj` with the field at `path` set from `text`."""
    name, rest = path[0], path[1:]
    hint = _field_hint(obj, name, prefix)
    current = getattr(obj, name)
    if rest:
        if not (dataclasses.is_dataclass(current) and not isinstance(current, type)):
            raise OverrideError(f"{prefix + name!r} is a value, not a group: "
                                f"no key {prefix + '.'.join(path)!r}")
        value = _set(current, rest, text, f"{prefix}{name}.")
    else:
        if dataclasses.is_dataclass(current) and not isinstance(current, type):
            raise OverrideError(f"{prefix + name!r} is a group; set one of its keys: "
                                f"{', '.join(f.name for f in dataclasses.fields(current))}")
        value = _parse(text, hint, prefix + name)
    try:
        return dataclasses.replace(obj, **{name: value})
    except (ValueError, TypeError) as e:
        raise OverrideError(f"{prefix + '.'.join(path)}={text}: {e}") from None


def set_fields(obj, assignments):
    """A copy of dataclass `obj` with every `key=value` of `assignments` applied, in order."""
    for assignment in assignments:
        path, text = split(assignment)
        obj = _set(obj, path, text)
    return obj


def _get(obj, path: list[str]):
    for name in path:
        obj = getattr(obj, name)
    return obj


def split(assignment: str) -> tuple[list[str], str]:
    key, sep, text = assignment.partition("=")
    if not sep or not key.strip():
        raise OverrideError(f"--set {assignment!r}: expected KEY=VALUE")
    return key.strip().split("."), text.strip()


def apply(preset, assignments) -> object:
    """The preset with every `key=value` of `assignments` applied, in order. Keys under
    STAGE_ROOTS are kept in `preset.stage_overrides` (applied by `stage_configs`); explore and
    regions keys also reach every variant that does not set the field itself (its value differs
    from the preset's). Variants are checked once all assignments are made, so that fields that
    must agree (explore.n_regions, regions.cluster.n_regions) can be set one after the other."""
    from experiments.configs import LiveConfig, RoutingConfig
    from mjx_sim import dataset as ds

    sub_configs = dict(zip(SUB_CONFIG_ROOTS, (LiveConfig, RoutingConfig), strict=True))
    base = preset
    for_variants, for_sub = [], {root: [] for root in sub_configs}
    runs = {}
    for assignment in assignments:
        path, text = split(assignment)
        if path[0] == RUNS_ROOT:
            names = [e.name for e in preset.experiments]
            if len(path) != 2 or path[1] not in names:
                raise OverrideError(f"--set {assignment!r}: expected runs.<experiment>=N, "
                                    f"experiments: {', '.join(names)}")
            n = _parse(text, int, ".".join(path))
            if n < 1:
                raise OverrideError(f"--set {assignment!r}: runs must be >= 1")
            runs[path[1]] = n
            continue
        if path[0] in sub_configs:
            if len(path) < 2:
                raise OverrideError(f"--set {assignment!r}: name a field, e.g. live.engine "
                                    f"or routing.levels")
            _set(sub_configs[path[0]](), path[1:], text, f"{path[0]}.")  # validated now
            for_sub[path[0]].append((path[1:], text))
            continue
        if path[0] not in valid_roots(preset):
            raise OverrideError(f"unknown key {'.'.join(path)!r}; valid keys at the top level: "
                                f"{', '.join(valid_roots(preset))}")
        if path[0] in STAGE_ROOTS:
            stage = ds.StageConfigs.for_dataset(preset.dataset)
            _set(stage, path, text)  # validated now, applied when the dataset is made
            preset = dataclasses.replace(
                preset, stage_overrides=preset.stage_overrides + ((".".join(path), text),))
            continue
        preset = _set(preset, path, text)
        if path[0] in ("explore", "regions") and len(path) > 1:
            for_variants.append((assignment, path, text))

    def variant(v, experiment):
        parts = {"explore": v.explore, "regions": v.regions}
        for _, path, text in for_variants:
            # a row of a sweep over this field (epsilon, region count) keeps its value, even
            # where it equals the preset's
            swept = v.value is not None and len({repr(_get(u, path))
                                                 for u in experiment.variants}) > 1
            if not swept and _get(v, path) == _get(base, path):
                parts[path[0]] = _set(parts[path[0]], path[1:], text, f"{path[0]}.")
        for root, sets in for_sub.items():
            sub = getattr(v, root)
            if sub is not None:
                for path, text in sets:
                    sub = _set(sub, path, text, f"{root}.")
                parts[root] = sub
        try:
            return dataclasses.replace(v, **parts)
        except ValueError as e:
            raise OverrideError(f"--set {', '.join(a for a, _, _ in for_variants)}: {e}") from None

    if for_variants or any(for_sub.values()):
        preset = dataclasses.replace(preset, experiments=tuple(
            dataclasses.replace(e, variants=tuple(variant(v, e) for v in e.variants))
            for e in preset.experiments))
    if runs:
        preset = dataclasses.replace(preset, experiments=tuple(
            dataclasses.replace(e, variants=tuple(dataclasses.replace(v, n_runs=runs[e.name])
                                                  for v in e.variants))
            if e.name in runs else e for e in preset.experiments))
    return dataclasses.replace(preset, overrides=preset.overrides + tuple(assignments))


def stage_configs(preset):
    """The simulation's stage configs of `preset`: its dataset's physics variant with the
    preset's stage overrides applied."""
    from mjx_sim import dataset as ds

    stage = ds.StageConfigs.for_dataset(preset.dataset)
    for key, text in preset.stage_overrides:
        stage = _set(stage, key.split("."), text)
    return stage


def valid_roots(preset) -> list[str]:
    """The first parts a key may start with: the preset's config fields and the stage roots."""
    fixed = ("name", "experiments", "overrides", "stage_overrides")
    return ([f.name for f in dataclasses.fields(preset) if f.name not in fixed]
            + list(STAGE_ROOTS) + list(SUB_CONFIG_ROOTS) + [RUNS_ROOT])
