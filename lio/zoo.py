"""The pretrained models that ship with lio, by name (top floor).

* :data:`MODELS_DIR`: ``lio/pretrained/<name>/`` holds ``model.ckpt``, ``filter.yaml`` (the filter
  configuration tuned for it) and ``MODEL_CARD.md``;
* :func:`pretrained_names`, :func:`is_model_name`: which names there are, whether a ``--checkpoint`` is one;
* :func:`resolve_checkpoint`, :func:`resolve_model`: a name -> its checkpoint (and its ``filter.yaml``);
* :func:`list_pretrained`: ``lio models --pretrained``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from lio.errors import LioError
from lio.resources import pretrained_dir

#: Pretrained models (package data, :func:`lio.resources.pretrained_dir`), one folder each.
MODELS_DIR = pretrained_dir()
PRETRAINED_CHECKPOINT = "model.ckpt"
PRETRAINED_FILTER = "filter.yaml"


def pretrained_names(models_dir: Path = MODELS_DIR) -> list[str]:
    """The names of the pretrained models (folders of ``models_dir`` holding a ``model.ckpt``), sorted."""
    if not models_dir.is_dir():
        return []
    return sorted(d.name for d in models_dir.iterdir() if (d / PRETRAINED_CHECKPOINT).is_file())


def is_model_name(checkpoint: str | Path) -> bool:
    """Whether ``checkpoint`` reads as a pretrained model's name: no folder part, no suffix, no such file (a
    folder of that name, e.g. the data converted into ``./pyshoe``, is no checkpoint and does not hide it)."""
    text = str(checkpoint)
    return "/" not in text and "\\" not in text and not Path(text).suffix and not Path(text).is_file()


def resolve_checkpoint(checkpoint: str | Path) -> Path:
    """A checkpoint path as given, or a pretrained model's name -> ``lio/pretrained/<name>/model.ckpt``."""
    if not is_model_name(checkpoint):
        return Path(checkpoint)
    name = str(checkpoint)
    if name in pretrained_names():
        return MODELS_DIR / name / PRETRAINED_CHECKPOINT
    known = ", ".join(pretrained_names()) or "none"
    raise LioError(
        f"no such checkpoint file and no pretrained model named {name!r} (pretrained: {known})", field="--checkpoint"
    )


def resolve_model(checkpoint: str | Path | None, config: str | Path | None) -> tuple[Path | None, Path | None]:
    """``--checkpoint`` and ``--config`` with a pretrained model's name resolved: its ``model.ckpt`` and,
    where no ``config`` is given, its ``filter.yaml`` (the configuration tuned for it)."""
    if checkpoint is None:
        return None, None if config is None else Path(config)
    path = resolve_checkpoint(checkpoint)
    if config is None and is_model_name(checkpoint) and (path.parent / PRETRAINED_FILTER).is_file():
        return path, path.parent / PRETRAINED_FILTER
    return path, None if config is None else Path(config)


def list_pretrained(models_dir: Path = MODELS_DIR) -> list[dict[str, Any]]:
    """``lio models --pretrained``: per pretrained model its name, network, parameters, IMU rate, window,
    orientation source, file size, whether a tuned ``filter.yaml`` travels with it and its card's title."""
    from network.model_files import load_checkpoint_model, metadata

    rows = []
    for name in pretrained_names(models_dir):
        ckpt = models_dir / name / PRETRAINED_CHECKPOINT
        model, cfg = load_checkpoint_model(ckpt)
        meta = metadata(cfg, model)
        card = models_dir / name / "MODEL_CARD.md"
        title = card.read_text().splitlines()[0].lstrip("# ").strip() if card.is_file() else ""
        rows.append(
            {
                "name": name,
                "model": meta["model"]["name"],
                "parameters": sum(p.numel() for p in model.parameters()),
                "imu_rate_hz": meta["imu_rate_hz"],
                "window_samples": meta["window_samples"],
                "orientation_source": meta["orientation_source"],
                "size_mb": round(ckpt.stat().st_size / 1e6, 2),
                "filter_config": (models_dir / name / PRETRAINED_FILTER).is_file(),
                "card": title,
            }
        )
    return rows
