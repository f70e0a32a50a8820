#!/usr/bin/env bash
# The test command the README gives. Fast suite (< 10 min on 2 cores); the long
# checks behind the `slow` marker run with `scripts/test.sh -m slow`.
set -euo pipefail
cd "$(dirname "$0")/.."
exec .venv/bin/python -m pytest -q "$@"
