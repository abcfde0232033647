#!/usr/bin/env bash
# Create or refresh .venv with qspm installed (editable) and its test extras.
# Re-installs only when pyproject.toml changes, so the two README commands stay fast.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="$root/.venv"
stamp="$venv/.qspm-installed"
want="$(sha256sum "$root/pyproject.toml" | cut -d' ' -f1)"
if [ ! -x "$venv/bin/python" ]; then
  echo "creating $venv" >&2
  python3 -m venv "$venv"
fi
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  echo "installing qspm and its dependencies into $venv (first run takes a minute)" >&2
  "$venv/bin/python" -m pip install --quiet --upgrade pip >&2
  # The build backend warns that an editable install sees same-named folders first: that is the point.
  PYTHONWARNINGS=ignore "$venv/bin/python" -m pip install --quiet -e "$root[bench,test]" >&2
  echo "$want" > "$stamp"
fi
