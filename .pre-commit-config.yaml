# The same checks as `make lint`, from the active environment (`pip install -e '.[dev]'`, then
# `pre-commit install`); local hooks only, nothing is downloaded.
repos:
  - repo: local
    hooks:
      - id: ruff-check
        name: ruff check
        entry: ruff check --force-exclude
        language: system
        types_or: [python, pyi]
      - id: ruff-format
        name: ruff format
        entry: ruff format --check --force-exclude
        language: system
        types_or: [python, pyi]
      - id: mypy
        name: mypy (lio, network, filter)
        entry: mypy
        language: system
        types_or: [python, pyi]
        pass_filenames: false
