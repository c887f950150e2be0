#!/usr/bin/env python
"""Count the settings a user can reach from the YAML sections each fusing estimator reads.

``lio filter --config`` turns a YAML into :class:`lio.settings.FilterSettings`; the EKF receives its
``ekf:`` section (:class:`filter.ekf.EkfConfig` with the nested ``imu``, ``init``, ``zupt``, ``health``
sections) and, through the network whose covariance it fuses, ``network_calibration:``; the smoother
its ``smoother:`` section and ``network_calibration:``. (``network_orientation_source`` only cuts the
windows of the network-only estimators; ``velocity_rts`` is ``network_rts``'s.) A leaf is a field
whose type is not itself a config class: ``imu.noise`` (a preset name or a mapping of four densities)
is one setting.

    python tools/count_settings.py            # the two counts
    python tools/count_settings.py --list     # and every dotted path with its default
    python tools/count_settings.py --check    # exit 1 unless each count <= BUDGET and every setting
                                              # is named in the page's Settings tables

The pages are docs/filters_ekf.md and docs/filters_smoother.md; a setting is documented when its
dotted path (``ekf.imu.noise_scale``) opens a table row of the page's ``## Settings`` section.
"""

from __future__ import annotations

import argparse
import dataclasses
import re
import sys
import typing
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

#: Settings reachable by one estimator's YAML sections, at most.
BUDGET = 40

#: estimator -> (documentation page, YAML sections it reads as (key, config class path)).
ESTIMATORS = {
    "ekf": (
        "docs/filters_ekf.md",
        (("ekf", "filter.ekf:EkfConfig"), ("network_calibration", "lio.calibration:NetworkCalibration")),
    ),
    "smoother": (
        "docs/filters_smoother.md",
        (("smoother", "filter.smoother:SmootherConfig"), ("network_calibration", "lio.calibration:NetworkCalibration")),
    ),
}


def _load(ref: str) -> type:
    import importlib

    module, name = ref.split(":")
    return getattr(importlib.import_module(module), name)


def _strip(tp: Any) -> Any:
    while typing.get_origin(tp) is typing.Annotated:
        tp = typing.get_args(tp)[0]
    return tp


def leaves(cls: type, prefix: str) -> list[tuple[str, Any]]:
    """``(dotted path, default)`` of every leaf setting of config class ``cls`` (nested config classes walked)."""
    from lio.config import is_lio_config

    hints = typing.get_type_hints(cls, include_extras=True)
    out: list[tuple[str, Any]] = []
    defaults = cls()
    for f in dataclasses.fields(cls):
        if not f.init:
            continue
        tp = _strip(hints[f.name])
        path = f"{prefix}.{f.name}"
        if isinstance(tp, type) and is_lio_config(tp):
            out += leaves(tp, path)
        else:
            out.append((path, getattr(defaults, f.name)))
    return out


def settings_keys() -> tuple[str, ...]:
    """The top-level keys ``load_filter_settings`` accepts."""
    from lio.settings import SETTINGS_KEYS

    return tuple(SETTINGS_KEYS)


def reachable(estimator: str) -> list[tuple[str, Any]]:
    """Every leaf setting the ``estimator`` ("ekf" or "smoother") reads, with its default."""
    keys = settings_keys()
    out: list[tuple[str, Any]] = []
    for key, ref in ESTIMATORS[estimator][1]:
        if key not in keys:
            raise SystemExit(f"section {key!r} is not a key of the filter YAML ({', '.join(keys)})")
        out += leaves(_load(ref), key)
    return out


def documented(page: Path) -> set[str]:
    """The dotted paths named in the first column of the tables of the ``## Settings`` section of
    ``page`` (rows ``| `ekf.imu.noise_scale` | default | unit | meaning |``)."""
    text = page.read_text() if page.is_file() else ""
    m = re.search(r"^## Settings\b.*?(?=^## |\Z)", text, flags=re.M | re.S)
    rows = re.findall(r"^\|\s*`([A-Za-z_][\w.]*)`\s*\|", m.group(0), flags=re.M) if m else []
    return set(rows)


def check(root: Path = REPO) -> list[str]:
    """The problems: a count above :data:`BUDGET`, a reachable setting missing from its page's tables."""
    problems = []
    for est, (page, _) in ESTIMATORS.items():
        paths = [p for p, _ in reachable(est)]
        if len(paths) > BUDGET:
            problems.append(f"{est}: {len(paths)} settings, more than {BUDGET}")
        named = documented(root / page)
        problems += [f"{est}: {p} is not in the Settings tables of {page}" for p in paths if p not in named]
    return problems


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--list", action="store_true", help="print every setting with its default")
    ap.add_argument("--check", action="store_true", help="exit 1 on a count above the budget or an undocumented one")
    args = ap.parse_args(argv)
    for est in ESTIMATORS:
        items = reachable(est)
        print(f"{est}: {len(items)} settings")
        if args.list:
            for path, default in items:
                print(f"  {path} = {default!r}")
    if args.check:
        problems = check()
        for p in problems:
            print(p, file=sys.stderr)
        if problems:
            return 1
        print(f"ok: both within {BUDGET}, all documented")
    return 0


if __name__ == "__main__":
    sys.exit(main())
