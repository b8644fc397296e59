# softstewart tasks. Recipes use the project's virtual environment (.venv).
set shell := ["bash", "-uc"]

venv := justfile_directory() / ".venv/bin"

# list recipes
default:
    @just --list

# run the test suite (unit, integration, e2e)
test *ARGS:
    {{venv}}/python -m pytest {{ARGS}}

# run every benchmark in bench/ (each prints JSON figures)
bench *ARGS:
    for b in bench/bench_*.py; do echo "== $b"; {{venv}}/python "$b" {{ARGS}} || exit 1; done

# lint with ruff
lint:
    {{venv}}/ruff check shared services tests bench

# format with ruff
fmt:
    {{venv}}/ruff format shared services tests bench
