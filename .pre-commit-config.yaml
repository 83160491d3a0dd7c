# pre-commit install   (then these run on every commit; `pre-commit run --all-files` runs them all)
# ruff and mypy use the project's venv (.venv, made by deploy/install.sh), so they check with the
# same ruff and mypy versions and the same dependencies as .ci/run.
repos:
  - repo: https://github.com/pre-commit/pre-commit-hooks
    rev: v5.0.0
    hooks:
      # plots and other large outputs are regenerated, not committed (python -m benchmarks.plots;
      # docs/experiments/README.md): refuse any added file over 500 KB
      - id: check-added-large-files
        args: ["--maxkb=500"]
  - repo: local
    hooks:
      - id: ruff
        name: ruff check
        entry: .venv/bin/ruff check --force-exclude
        language: system
        types: [python]
      - id: mypy
        name: mypy (pyproject [tool.mypy])
        entry: .venv/bin/mypy
        language: system
        types: [python]
        pass_filenames: false
