#!/usr/bin/env bash
# Make the venvs in which tests/test_dataset.py loads a LeRobot export with the real lerobot:
# .lerobot-venvs/v2.1 (lerobot 0.3.3, the layout openpi reads) and .lerobot-venvs/v3.0 (lerobot
# 0.4.4, the current one). About a minute each; a venv already made is kept.
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
root=$(cd "$here/../.." && pwd)
for version in v2.1 v3.0; do
  venv="$root/.lerobot-venvs/$version"
  if [ -x "$venv/bin/python" ] && "$venv/bin/python" -c "import lerobot" 2>/dev/null; then
    continue
  fi
  rm -rf "$venv"
  python3 -m venv "$venv"
  "$venv/bin/pip" install -q --disable-pip-version-check torch==2.13.0
  "$venv/bin/pip" install -q --disable-pip-version-check --no-deps -r "$here/requirements-$version.txt"
done
