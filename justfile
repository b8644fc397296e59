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

# the paper's experiments as the results page ran them; run it again to continue (e.g. `just paper --jobs 2 --device cuda`)
paper *ARGS:
    {{venv}}/softstewart reproduce --cells all --configs paper,recommended --seeds 0-2 {{ARGS}}

# start the sim rig's services and a default run, Ctrl-C stops all (lab: hw=1 port=/dev/ttyUSB0 camera=opencv:0)
up *ARGS:
    {{venv}}/python -m services.launcher {{ARGS}}

# stop what `just up` started (its pid file)
down *ARGS:
    {{venv}}/python -m services.launcher down {{ARGS}}

# lint with ruff
lint:
    {{venv}}/ruff check shared services tests bench

# format with ruff
fmt:
    {{venv}}/ruff format shared services tests bench
