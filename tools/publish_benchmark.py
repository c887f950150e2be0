"""Publish a finished benchmark into this checkout: its page into docs/results/, its model into lio/pretrained/.

    lio benchmark pyshoe --out lio_benchmark_pyshoe
    python tools/publish_benchmark.py lio_benchmark_pyshoe

``lio benchmark`` writes only into its working folder; this tool is the one place that writes results and
models into the repository (``lio.benchmark_report.publish``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path, help="the working folder of a finished `lio benchmark NAME --out OUT`")
    parser.add_argument("--results-dir", type=Path, default=ROOT / "docs" / "results")
    parser.add_argument("--pretrained-dir", type=Path, default=ROOT / "lio" / "pretrained")
    args = parser.parse_args(argv)
    from lio.benchmark_report import publish
    from lio.errors import LioError

    try:
        written = publish(args.out, args.results_dir, args.pretrained_dir)
    except LioError as exc:
        print(f"publish_benchmark: error: {exc}", file=sys.stderr)
        return 2
    for p in written:
        print(f"wrote {p}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
