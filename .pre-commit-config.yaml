# pre-commit install   (then these run on every commit; `pre-commit run --all-files` runs them all)
# Both hooks use the project's venv (.venv, made by deploy/install.sh), so they check with the
# same ruff and mypy versions and the same dependencies as .ci/run.
repos:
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
