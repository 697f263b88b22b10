#!/usr/bin/env bash
# The Pythons dualpilot runs on, checked on this machine (the test command runs this):
# - each other supported interpreter found (python3.11, python3.12): a fresh venv, `pip install -e .`,
#   then `dualpilot demo --seconds 5`;
# - each unsupported one found (python3.10, python3.13): pip must refuse the install, naming the range.
# An interpreter the machine does not have is said and skipped.
set -uo pipefail
cd "$(dirname "$0")/.."
SUPPORTED="3.11 3.12"
UNSUPPORTED="3.10 3.13"
RANGE=$(python3 -c 'import tomllib; print(tomllib.load(open("pyproject.toml", "rb"))["project"]["requires-python"])')
current=$(python3 -c 'import sys; print(f"{sys.version_info[0]}.{sys.version_info[1]}")')
failed=0
# pythonX.Y on the PATH, else a pyenv build of it (pyenv's shims run only the versions it has selected)
find_python() {
  if command -v "python$1" >/dev/null 2>&1 && "python$1" -c 'pass' >/dev/null 2>&1; then
    command -v "python$1"
    return
  fi
  local root
  root=$(pyenv root 2>/dev/null) || return 1
  for p in "$root"/versions/"$1".*/bin/"python$1"; do
    if [ -x "$p" ] && "$p" -c 'pass' >/dev/null 2>&1; then
      echo "$p"
      return
    fi
  done
  return 1
}
for v in $SUPPORTED; do
  if [ "$v" = "$current" ]; then
    echo "pythons: Python $v runs the test suite above"
    continue
  fi
  if ! py=$(find_python "$v"); then
    echo "pythons: Python $v: not on this machine, not checked"
    continue
  fi
  venv=$(mktemp -d)
  start=$(date +%s)
  if "$py" -m venv "$venv" && "$venv/bin/pip" install -q --disable-pip-version-check -e . >"$venv/install.log" 2>&1 \
     && (cd "$venv" && "$venv/bin/dualpilot" demo --seconds 5 >"$venv/demo.log" 2>&1); then  # its runs stay in the venv
    echo "pythons: Python $("$py" -c 'import platform; print(platform.python_version())'): installed, demo --seconds 5 passed ($(( $(date +%s) - start )) s)"
  else
    echo "pythons: Python $v: FAILED; the last lines:" >&2
    tail -5 "$venv/install.log" "$venv/demo.log" 2>/dev/null >&2
    failed=1
  fi
  rm -rf "$venv"
done
for v in $UNSUPPORTED; do
  if ! py=$(find_python "$v"); then
    echo "pythons: Python $v: not on this machine, not checked"
    continue
  fi
  out=$("$py" -m pip install --dry-run --no-deps --disable-pip-version-check -e . 2>&1)
  refusal=$(echo "$out" | grep "requires a different Python")
  named=1
  for bound in ${RANGE//,/ }; do  # pip writes the range's bounds in its own order
    echo "$refusal" | grep -qF -- "$bound" || named=0
  done
  if [ -n "$refusal" ] && [ "$named" -eq 1 ]; then
    echo "pythons: Python $v: pip refuses the install ($(echo "$out" | grep -o "requires a different Python.*" | head -1))"
  else
    echo "pythons: Python $v: pip did not refuse the install with the range $RANGE:" >&2
    echo "$out" | tail -3 >&2
    failed=1
  fi
  # run from the source tree instead of installed: one line naming the supported range
  said=$("$py" -m tools.cli demo 2>&1 >/dev/null)
  if [ "$(echo "$said" | wc -l)" -eq 1 ] && echo "$said" | grep -q "dualpilot runs on Python 3.11 and 3.12"; then
    echo "pythons: Python $v: dualpilot from the source tree says: $said"
  else
    echo "pythons: Python $v: dualpilot from the source tree did not refuse in one line: $said" >&2
    failed=1
  fi
done
exit "$failed"
