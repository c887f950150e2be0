"""``python -m lio.cli``: the ``lio`` command."""

from lio.cli import main

main()
