#!/usr/bin/env bash
# Make the venvs in which tests/test_dataset.py loads a LeRobot export with the real lerobot:
# .lerobot-venvs/v2.1 (lerobot 0.3.3, the layout openpi reads) and .lerobot-venvs/v3.0 (lerobot
# 0.4.4, the current one). Under a minute each; running it again only installs what a pin lacks.
#
# Disk is the constraint (a full copy of torch and pyarrow per venv cost 1.5 GB each): a .pth
# line puts the site-packages of the environment that runs this script (the one the tests run
# in, which has torch) behind each venv's own. pip counts a pin that the outer environment
# already meets at exactly that version as installed, and installs every other pin into the venv,
# where it shadows the outer copy; so each venv sees exactly its pinned versions.
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
root=$(cd "$here/../.." && pwd)
torch_site=$(python3 -c "import os, torch; print(os.path.dirname(os.path.dirname(torch.__file__)))")
for version in v2.1 v3.0; do
  venv="$root/.lerobot-venvs/$version"
  [ -x "$venv/bin/python" ] || python3 -m venv "$venv"
  venv_site=$("$venv/bin/python" -c "import sysconfig; print(sysconfig.get_paths()['purelib'])")
  echo "$torch_site" > "$venv_site/zz-outer-site.pth"
  "$venv/bin/pip" install -q --disable-pip-version-check --no-deps -r "$here/requirements-$version.txt"
done
