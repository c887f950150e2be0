"""Record the motion envelope of a checkpoint's training data in a checkpoint trained before lio recorded it.

    python tools/stamp_envelope.py lio/pretrained/pyshoe/model.ckpt DATA_DIR [--split train]

``lio train`` writes the envelope (:mod:`lio.envelope`) into every checkpoint it saves; this tool gives an older
checkpoint the envelope of ``DATA_DIR``'s ``--split`` sequences (the ones it was trained on), so that runs with it
are judged against it. The checkpoint is rewritten in place, atomically; nothing else in it changes.
"""

from __future__ import annotations

import argparse
import io
import sys
import tempfile
from pathlib import Path


def stamp(ckpt: Path, data_dir: Path, split: str) -> dict:
    """Write the envelope of ``data_dir``'s ``split`` into ``ckpt``'s ``lio_data``; return it as JSON."""
    import torch

    from lio.data.windows import WindowConfig, WindowDataset
    from lio.outputs import atomic_write

    state = torch.load(ckpt, map_location="cpu", weights_only=True)
    data_cfg = state["hyper_parameters"]["config"].get("data", {})
    config = WindowConfig(orientation_source=data_cfg.get("orientation_source", "gt"))
    with tempfile.TemporaryDirectory() as cache:
        env = WindowDataset.from_split(data_dir, split, config, cache_dir=cache).motion_envelope().to_json()
    state.setdefault("lio_data", {})["envelope"] = env
    buf = io.BytesIO()
    torch.save(state, buf)
    with atomic_write(ckpt, "wb") as fh:
        fh.write(buf.getvalue())
    return env


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", type=Path)
    parser.add_argument("data", type=Path, help="the converted data set the checkpoint was trained on")
    parser.add_argument("--split", default="train", help="the split it was trained on (default: train)")
    args = parser.parse_args(argv)
    from lio.errors import LioError

    try:
        env = stamp(args.checkpoint, args.data, args.split)
    except LioError as exc:
        print(f"stamp_envelope: {exc}", file=sys.stderr)
        return 2
    print(f"{args.checkpoint}: {env}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
