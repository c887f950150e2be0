"""Options and help texts that several commands share, each defined once.

A typer ``Option`` object here is the default of the parameter of that name in each command that takes it
(typer copies it when it builds a command). An option whose type is a registry's Enum (:mod:`lio.cli.choices`)
has a plain string default: typer turns it into the Enum's member.
"""

from __future__ import annotations

from pathlib import Path

import typer

FILTER_CONFIG_HELP = (
    "YAML with ekf: / smoother: / velocity_rts: mappings of filter.ekf.EkfConfig / "
    "filter.smoother.SmootherConfig / filter.velocity_rts.VelocityRtsConfig fields (ekf: and smoother: "
    "share the sections imu: and init:; see docs/architecture.md)."
)
CHECKPOINT_HELP = (
    "Trained model: a .ckpt from lio train, a .pt2 / .onnx from lio export, or a pretrained model's name "
    "(lio models --pretrained; its filter.yaml is then the default --config)."
)

CHECKPOINT = typer.Option(None, "--checkpoint", metavar="CKPT", help=CHECKPOINT_HELP)
ORACLE = typer.Option(
    None, "--oracle", metavar="SIGMA", help="No network: ground-truth mean velocity + white noise of SIGMA m/s."
)
FILTER_CONFIG = typer.Option(None, "--config", help=FILTER_CONFIG_HELP)
FOLDS = typer.Option(
    None,
    "--folds",
    metavar="CROSSVAL",
    help="lio crossval's folder: every non-test sequence, each with the network of the fold that held it out "
    "(instead of --checkpoint on --split).",
)
RUNTIME = typer.Option(
    "torch", "--runtime", help="Network inference: torch, or onnx (ONNX Runtime; an .onnx model always runs on it)."
)
WORKERS = typer.Option(2, "--workers", min=1, help="Parallel worker processes (one sequence each).")
SCHEDULER = typer.Option(
    None,
    "--scheduler",
    metavar="ADDRESS",
    help="A Dask scheduler (tcp://host:8786): its workers run the jobs instead of --workers local processes "
    "(lio installed there, the same paths: a shared file system).",
)
#: ``--init`` of the commands over a split: its choices show in the help, lio filter's help says what each is.
INIT = typer.Option("gt", "--init", help="Filter start (see lio filter --help).")


def comma_list(text: str) -> list[str]:
    """A comma list option's names (``--methods ekf,smoother``), blanks dropped."""
    return [name.strip() for name in text.split(",") if name.strip()]


def folds_checkpoint(folds: Path | None, checkpoint: Path | None) -> Path | None:
    """The checkpoint a command checks its source with: ``checkpoint``, or with ``--folds`` the first fold's
    (each sequence is then scored with its own fold's network); both given is an error."""
    if folds is None:
        return checkpoint
    from lio.crossval import first_checkpoint
    from lio.errors import LioError

    if checkpoint is not None:
        raise LioError("give --folds or --checkpoint, not both", field="--folds")
    return first_checkpoint(folds)
