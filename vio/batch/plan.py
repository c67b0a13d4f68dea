"""Batch plans: parse and validate ``PLAN.yaml``, expand it into content-addressed runs.

A plan names sequences, configuration variants (overrides of the effective
configuration, optionally expanded over a grid), seeds and repetitions; see
:func:`load_plan` for every key. Each run's id is a hash of the dataset
identity (:func:`dataset_identity`), the full effective configuration, the
span, the repetition index and the vio version: the same plan gives the same
ids, and any change that can change a result gives a new one.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import itertools
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from vio import __version__
from vio.errors import ConfigError

PLAN_KEYS = ("sequences", "seconds", "start", "config", "variants", "grid", "seeds", "repetitions", "eval",
             "eval_plots", "compare", "best_metric", "shared")
BENCH_PREFIX = "bench:"


@dataclass(frozen=True)
class SequenceRef:
    """One sequence of a plan: its label, the path every worker reads, an optional ground-truth TUM."""

    label: str
    path: str
    gt_tum: str | None = None


@dataclass(frozen=True)
class RunSpec:
    """One run of a plan; everything a worker needs, plain data (picklable, JSON-able).

    Attributes:
        run_id: content address (hex).
        sequence, variant, seed, repetition: labels of the run.
        dataset: absolute path of the sequence (folder or bag); gt_tum: ground-truth override or None.
        start_s, seconds: the span [s] (seconds None: to the end).
        config_yaml: the full effective configuration (``vio config`` format).
        eval_config: :class:`vio.eval.config.EvalConfig` overrides (plan key ``eval``).
        eval_plots: write the per-run report plots.
        vio_version: the version that computed the id.
    """

    run_id: str
    sequence: str
    variant: str
    seed: int
    repetition: int
    dataset: str
    gt_tum: str | None
    start_s: float
    seconds: float | None
    config_yaml: str
    eval_config: dict[str, Any]
    eval_plots: bool
    vio_version: str

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @staticmethod
    def from_dict(d: dict[str, Any]) -> "RunSpec":
        return RunSpec(**d)


@dataclass(frozen=True)
class Plan:
    """A validated plan (paths resolved, variants expanded; the runs come from :func:`expand`)."""

    path: Path
    sequences: tuple[SequenceRef, ...]
    variants: dict[str, dict[str, Any]]
    seeds: tuple[int, ...]
    repetitions: int
    start_s: float
    seconds: float | None
    base_config: dict[str, Any]
    eval_config: dict[str, Any]
    eval_plots: bool
    compare: tuple[str, str] | None
    best_metric: str


def _err(plan: Path, key: str, msg: str) -> ConfigError:
    return ConfigError(f"{plan}: {key}: {msg}")


def _set_dotted(d: dict[str, Any], dotted: str, value: Any) -> None:
    parts = dotted.split(".")
    for p in parts[:-1]:
        cur = d.get(p)
        if not isinstance(cur, dict):
            cur = d[p] = {}
        d = cur
    d[parts[-1]] = value


def merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """``base`` deep-updated by ``over`` (nested mappings merge, anything else replaces)."""
    out = copy.deepcopy(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def effective_config(mapping: dict[str, Any]) -> Any:
    """The validated :class:`vio.config.VioConfig` of a nested override mapping (ConfigError naming the key)."""
    from vio.config import VioConfig
    from vio.configtools import from_mapping

    return from_mapping(VioConfig, mapping)  # every section checks its ranges when it is built


def _grid_name(name: str, combo: dict[str, Any]) -> str:
    last = [k.rsplit(".", 1)[-1] for k in combo]
    keys = last if len(set(last)) == len(last) else list(combo)
    return name + "/" + ",".join(f"{k}={v}" for k, v in zip(keys, combo.values()))


def _sequences(plan: Path, raw: Any, shared: Path | None, resolve: bool) -> tuple[SequenceRef, ...]:
    if not isinstance(raw, list) or not raw:
        raise _err(plan, "sequences", "expected a non-empty list of folders, bags or bench:NAME")
    out: list[SequenceRef] = []
    for i, item in enumerate(raw):
        key = f"sequences[{i}]"
        label = gt = None
        if isinstance(item, dict):
            unknown = set(item) - {"path", "name", "gt"}
            if unknown or "path" not in item:
                raise _err(plan, key, "a mapping needs 'path' and may have 'name' and 'gt' "
                           f"(got {sorted(item)})")
            label, gt, item = item.get("name"), item.get("gt"), item["path"]
        if not isinstance(item, str) or not item:
            raise _err(plan, key, f"expected a path or bench:NAME, got {item!r}")
        if item.startswith(BENCH_PREFIX):
            ref = _bench(plan, key, item[len(BENCH_PREFIX):], shared, resolve)
            ref = SequenceRef(str(label or ref.label), ref.path, gt or ref.gt_tum)
        else:
            p = Path(item).expanduser()
            p = p if p.is_absolute() else (plan.parent / p)
            p = p.resolve()
            ref = SequenceRef(str(label or (p.stem if p.suffix else p.name)), str(p), gt)
        if ref.gt_tum is not None and not Path(ref.gt_tum).is_absolute():
            ref = SequenceRef(ref.label, ref.path, str((plan.parent / ref.gt_tum).resolve()))
        if any(r.label == ref.label for r in out):
            raise _err(plan, key, f"sequence name {ref.label!r} is used twice (give one a 'name')")
        out.append(ref)
    return tuple(out)


def _bench(plan: Path, key: str, name: str, shared: Path | None, resolve: bool) -> SequenceRef:
    """A bench sequence by name, rendered (cached) now unless ``resolve`` is false."""
    from vio.sequences import SEQUENCES, bench_dataset, find_shared

    if name not in SEQUENCES:
        raise _err(plan, key, f"unknown bench sequence {name!r}; known: {', '.join(SEQUENCES)}")
    if not resolve:
        return SequenceRef(name, f"{BENCH_PREFIX}{name}")
    seq = SEQUENCES[name]
    # only the real-data sequences need the shared data folder
    folder = find_shared(shared) if (seq.semi_real or seq.real_head) else (shared or Path.cwd())
    dataset, gt = bench_dataset(seq, folder)
    return SequenceRef(name, str(Path(dataset).resolve()), None if gt is None else str(gt))


def _number(plan: Path, key: str, v: Any, minimum: float, strict: bool) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or (v <= minimum if strict else v < minimum):
        raise _err(plan, key, f"expected a number {'>' if strict else '>='} {minimum:g}, got {v!r}")
    return float(v)


def load_plan(path: str | Path, resolve_bench: bool = True) -> Plan:
    """Read and validate a plan file (one-line ConfigError naming the file and key).

    Keys: ``sequences`` (list of folder/bag paths relative to the plan, ``bench:NAME``, or
    ``{path, name, gt}``), ``seconds``/``start`` (span [s]), ``config`` (base YAML file),
    ``variants`` (name -> overrides; default ``{default: {}}``), ``grid`` (dotted key -> list:
    every variant is expanded over the product), ``seeds`` (config ``seed``; default [0]),
    ``repetitions`` (default 1), ``eval`` (EvalConfig overrides), ``eval_plots`` (per-run plots),
    ``compare`` ([A, B] variants for the paired comparison), ``best_metric`` (default ate_m),
    ``shared`` (the shared data folder for bench sequences).
    """
    from vio.config import load_config
    from vio.configtools import from_mapping, read_yaml, to_mapping
    from vio.eval.config import EvalConfig

    path = Path(path)
    data = read_yaml(path, "plan")
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level (keys: {', '.join(PLAN_KEYS)})")
    for k in data:
        if k not in PLAN_KEYS:
            import difflib

            close = difflib.get_close_matches(str(k), PLAN_KEYS, n=1)
            hint = f"did you mean '{close[0]}'?" if close else f"known keys: {', '.join(PLAN_KEYS)}"
            raise _err(path, str(k), f"unknown plan key; {hint}")
    shared = data.get("shared")
    shared = None if shared is None else (path.parent / str(shared)).resolve()
    _sequences(path, data.get("sequences"), shared, resolve=False)  # check names before any rendering
    seconds = data.get("seconds")
    seconds = None if seconds is None else _number(path, "seconds", seconds, 0.0, True)
    start = _number(path, "start", data.get("start", 0.0), 0.0, False)
    reps = data.get("repetitions", 1)
    if isinstance(reps, bool) or not isinstance(reps, int) or reps < 1:
        raise _err(path, "repetitions", f"expected an integer >= 1, got {reps!r}")
    seeds = data.get("seeds", [0])
    seeds = [seeds] if isinstance(seeds, int) and not isinstance(seeds, bool) else seeds
    if (not isinstance(seeds, list) or not seeds or any(isinstance(s, bool) or not isinstance(s, int) for s in seeds)
            or len(set(seeds)) != len(seeds)):
        raise _err(path, "seeds", f"expected a list of distinct integers, got {seeds!r}")

    base: dict[str, Any] = {}
    if data.get("config") is not None:
        try:
            base = to_mapping(load_config(path.parent / str(data["config"])))
        except ConfigError as err:
            raise _err(path, "config", str(err)) from None
    raw_vars = data.get("variants") or {"default": {}}
    if not isinstance(raw_vars, dict):
        raise _err(path, "variants", "expected a mapping name -> config overrides")
    grid = data.get("grid") or {}
    if not isinstance(grid, dict) or any(not isinstance(v, list) or not v for v in grid.values()):
        raise _err(path, "grid", "expected a mapping dotted.key -> non-empty list of values")
    if "seed" in grid:
        raise _err(path, "grid.seed", "seeds are set by the plan's 'seeds' key")
    variants: dict[str, dict[str, Any]] = {}
    for name, over in raw_vars.items():
        over = over or {}
        if not isinstance(over, dict):
            raise _err(path, f"variants.{name}", "expected a mapping of config overrides")
        if "seed" in over:
            raise _err(path, f"variants.{name}.seed", "seeds are set by the plan's 'seeds' key")
        combos = [dict(zip(grid, vals)) for vals in itertools.product(*grid.values())] if grid else [{}]
        for combo in combos:
            mapping = copy.deepcopy(over)
            for k, v in combo.items():
                _set_dotted(mapping, str(k), v)
            vname = _grid_name(str(name), combo) if combo else str(name)
            where = f"grid ({', '.join(f'{k}={v}' for k, v in combo.items())})" if combo else f"variants.{name}"
            try:
                effective_config(merge(base, mapping))
            except ConfigError as err:
                raise _err(path, where if not combo else f"variants.{name} x {where}", str(err)) from None
            variants[vname] = mapping
    try:
        eval_cfg = data.get("eval") or {}
        if not isinstance(eval_cfg, dict):
            raise ConfigError("expected a mapping of EvalConfig keys")
        from_mapping(EvalConfig, eval_cfg)
    except ConfigError as err:
        raise _err(path, "eval", str(err)) from None
    compare = data.get("compare")
    if compare is not None:
        if not isinstance(compare, list) or len(compare) != 2 or any(c not in variants for c in compare):
            raise _err(path, "compare", f"expected two variant names among {list(variants)}, got {compare!r}")
        compare = (str(compare[0]), str(compare[1]))
    elif len(variants) >= 2:
        compare = tuple(list(variants)[:2])
    from vio.eval.multirun import BASE_METRICS, SEGMENT_PREFIX

    best = data.get("best_metric", "ate_m")
    if best not in [m.key for m in BASE_METRICS] and not str(best).startswith(SEGMENT_PREFIX):
        raise _err(path, "best_metric", f"unknown metric {best!r}; known: {', '.join(m.key for m in BASE_METRICS)}")
    plots = data.get("eval_plots", False)
    if not isinstance(plots, bool):
        raise _err(path, "eval_plots", f"expected true/false, got {plots!r}")
    sequences = _sequences(path, data.get("sequences"), shared, resolve_bench)
    return Plan(path, sequences, variants, tuple(seeds), reps, start, seconds, base, eval_cfg, plots, compare, best)


def _file_digest(h: "hashlib._Hash", path: Path, head_tail: int | None = None) -> None:
    size = path.stat().st_size
    h.update(f"{path.name}:{size}:".encode())
    with open(path, "rb") as fh:
        if head_tail is None or size <= 2 * head_tail:
            h.update(fh.read())
        else:
            h.update(fh.read(head_tail))
            fh.seek(size - head_tail)
            h.update(fh.read(head_tail))


def dataset_identity(path: str | Path, gt_tum: str | None = None) -> str:
    """A content fingerprint of a sequence (independent of where it is stored).

    Folder: every ``*.csv`` and ``*.yaml`` under it (stamps, file lists, calibration, ground
    truth) plus the first, middle and last image of each camera. File (bag): its size and its
    first and last MiB. A missing path gives ``missing:PATH`` (its run fails and is recorded).
    """
    p = Path(path)
    h = hashlib.sha256()
    if p.is_dir():
        for f in sorted(x for x in p.rglob("*") if x.is_file() and x.suffix in (".csv", ".yaml")):
            h.update(str(f.relative_to(p)).encode())
            _file_digest(h, f)
        for cam in sorted(p.rglob("cam[0-9]")):
            images = sorted((cam / "data").glob("*.png")) if (cam / "data").is_dir() else []
            for i in sorted({0, len(images) // 2, len(images) - 1}) if images else ():
                _file_digest(h, images[i])
    elif p.is_file():
        _file_digest(h, p, head_tail=1 << 20)
    else:
        return f"missing:{p}"
    if gt_tum is not None:
        g = Path(gt_tum)
        if g.is_file():
            _file_digest(h, g)
        else:
            h.update(f"missing-gt:{g}".encode())
    return h.hexdigest()


def run_id(identity: str, config_yaml: str, start_s: float, seconds: float | None, repetition: int,
           version: str = __version__) -> str:
    """The content address of one run (24 hex digits)."""
    key = json.dumps({"dataset": identity, "config": config_yaml, "start_s": start_s, "seconds": seconds,
                      "repetition": repetition, "vio": version}, sort_keys=True)
    return hashlib.sha256(key.encode()).hexdigest()[:24]


def expand(plan: Plan) -> list[RunSpec]:
    """Every run of the plan: sequences x variants x seeds x repetitions, in that nesting order.

    Two variants with the same effective configuration give the same run id: that run is done
    once and reported under both names.
    """
    from vio.config import dump_config

    specs = []
    for seq in plan.sequences:
        identity = dataset_identity(seq.path, seq.gt_tum)
        for vname, over in plan.variants.items():
            for seed in plan.seeds:
                cfg = effective_config(merge(merge(plan.base_config, over), {"seed": seed}))
                text = dump_config(cfg)
                for rep in range(plan.repetitions):
                    rid = run_id(identity, text, plan.start_s, plan.seconds, rep)
                    specs.append(RunSpec(rid, seq.label, vname, seed, rep, seq.path, seq.gt_tum, plan.start_s,
                                         plan.seconds, text, dict(plan.eval_config), plan.eval_plots, __version__))
    return specs
