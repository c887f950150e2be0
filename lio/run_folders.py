"""Training run folders: one per training configuration, found again by its ``config.yaml`` (reused when
finished, resumed when killed), so that the experiments that train (``lio ablate``, ``lio benchmark``,
``lio crossval``) never train the same configuration twice."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from lio.config import to_dict

#: Marks a finished run in a run folder (written after training returned).
TRAIN_SUMMARY = "train_summary.json"


def _yaml_roundtrip(obj: Any) -> Any:
    import yaml

    return yaml.safe_load(yaml.safe_dump(obj, sort_keys=False))


def find_run_dir(runs_dir: Path, name: str, cfg: Any) -> tuple[Path, str]:
    """The run folder for training ``cfg`` under ``runs_dir``: one whose ``config.yaml`` equals it
    (``"done"`` if finished, ``"resume"`` if it has ``checkpoints/last.ckpt``, else ``"new"``) or the
    first free ``<name>``, ``<name>-2``, ... (``"new"``)."""
    import yaml

    want = _yaml_roundtrip(to_dict(cfg))
    k = 1
    while True:
        d = runs_dir / (name if k == 1 else f"{name}-{k}")
        if not d.exists() or (d.is_dir() and not any(d.iterdir())):
            return d, "new"
        try:
            have = yaml.safe_load((d / "config.yaml").read_text())
        except (OSError, yaml.YAMLError):
            have = None
        if have == want:
            if (d / TRAIN_SUMMARY).is_file() and (d / "checkpoints" / "best.ckpt").is_file():
                return d, "done"
            return d, "resume" if (d / "checkpoints" / "last.ckpt").is_file() else "new"
        k += 1
