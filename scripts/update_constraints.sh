#!/usr/bin/env bash
# Writes constraints.txt, the versions of every Python package the set-up installs, from a
# virtual environment (default .venv-latest, the one `make test-latest` builds with the newest
# versions). Update the pins with `make test-latest` and, when it passes, `make constraints`.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV="${1:-.venv-latest}"
if [ ! -x "$VENV/bin/python" ]; then
  echo "[constraints] no virtual environment at $VENV: run make test-latest first" >&2
  exit 1
fi
{
  echo "# The versions of every Python package scripts/setup.sh installs (make setup, make test,"
  echo "# CI), from \`pip freeze\` of a virtual environment that passed the suite."
  echo "# Regenerate: make test-latest && make constraints. The package's own dependencies in"
  echo "# pyproject.toml keep compatible ranges; these pins are for the tested environment only."
  # the local version label (torch's +cpu) left out: the pin matches any build of the version
  "$VENV/bin/python" -m pip freeze --all --exclude-editable 2>/dev/null |
    grep -v -i -E '^(diffcloth|-e )' | sed -E 's/\+[A-Za-z0-9.]+$//' | LC_ALL=C sort -f
} > constraints.txt
echo "[constraints] wrote constraints.txt ($(grep -c '==' constraints.txt) pins from $VENV)"
