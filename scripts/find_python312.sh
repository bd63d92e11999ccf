#!/usr/bin/env bash
# Prints the path of a working Python 3.12 interpreter (LeRobot 0.6.1 needs >= 3.12), or fails.
for candidate in "${PYTHON312:-}" \
                 "$(pyenv root 2>/dev/null)/versions/3.12.1/bin/python3.12" \
                 python3.12 python3; do
  [ -n "$candidate" ] || continue
  if "$candidate" -c 'import sys; sys.exit(0 if sys.version_info[:2] == (3, 12) else 1)' 2>/dev/null; then
    command -v "$candidate" || echo "$candidate"
    exit 0
  fi
done
echo "no Python 3.12 found: install it (e.g. 'pyenv install 3.12.1') or set PYTHON312=/path/to/python3.12" >&2
exit 1
