"""A run's use of saved maps (``vio run --map / --require-map / --update-map``): before and after the pipeline."""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from pathlib import Path

from vio.errors import ConfigError, VioError
from vio.mapstore import MapError, VioMap, load_map, map_folder
from vio.types import RunResult

log = logging.getLogger("vio.map")


@dataclass(frozen=True)
class MapOptions:
    """What a run does with maps.

    Attributes:
        path: a map folder or a run folder holding ``map/`` to localise in (None: no prior map).
        require: fail (no output written) when the run never relocalises in that map.
        update: the run's ``map/`` is the prior map extended by this run's keyframes.
    """

    path: Path | None = None
    require: bool = False
    update: bool = False


class NotLocalisedError(VioError):
    """``--require-map`` and the run never relocalised in the map."""


def open_prior_map(opts: MapOptions, loop_closure: bool) -> tuple[VioMap | None, Path | None]:
    """(the loaded prior map, its folder), or (None, None) without ``opts.path``; errors are one line."""
    if opts.path is None:
        if opts.require or opts.update:
            raise ConfigError("--require-map and --update-map need --map RUN_OR_MAP_DIR")
        return None, None
    if not loop_closure:
        raise ConfigError("--map needs loop closure (place recognition); drop --no-loop-closure")
    folder = map_folder(opts.path)
    return load_map(folder), folder


def finish_map(result: RunResult, opts: MapOptions, session: dict) -> RunResult:
    """Check the relocalisation and record ``session`` (dataset, span, version) in the map to save.

    Never relocalised: a warning (the output is odometry in its own frame), or with ``opts.require``
    :class:`NotLocalisedError`.
    """
    stats = result.stats.get("map")
    if opts.path is not None and stats is not None and not stats.get("relocalised"):
        rej = (stats.get("recognition") or {}).get("rejections") or "no candidate above the score threshold"
        why = (f"never relocalised in the map ({stats.get('map_keyframes')} map keyframes; rejected: {rej}); "
               "the output is odometry in its own frame")
        if opts.require:
            raise NotLocalisedError(f"{opts.path}: {why} (--require-map)")
        if opts.update:
            why += "; --update-map: map/ holds this run's keyframes only, in that frame"
        log.warning(why)
        print(f"warning: {why}")
    m = result.saved_map
    if m is None:
        return result
    sessions = tuple(m.sessions[:-1]) + ({**m.sessions[-1], **session},) if m.sessions else (session,)
    return replace(result, saved_map=replace(m, sessions=sessions))


__all__ = ["MapError", "MapOptions", "NotLocalisedError", "finish_map", "open_prior_map"]
