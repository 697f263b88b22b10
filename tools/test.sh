#!/usr/bin/env bash
# Install dualpilot with its test, model, batch and view extras, then run the whole test suite.
# This is the README's test command; .ci/run calls exactly this.
set -euo pipefail
cd "$(dirname "$0")/.."
# the SocketCAN suite runs in a small VM (tools/vm.py): QEMU, Debian's kernel, busybox, can-utils
VM_PACKAGES="qemu-system-x86 linux-image-amd64 busybox-static can-utils"
if ! dpkg -s $VM_PACKAGES >/dev/null 2>&1; then
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends $VM_PACKAGES >/dev/null
fi
python3 -m pip install -q --disable-pip-version-check -e ".[test,models,batch,view]"
python3 -m ruff check .
set +e
python3 -m pytest -q "$@"
rc=$?
set -e
if [ "$rc" -eq 5 ]; then
  echo "pytest collected no tests: failing (exit code 5 is not a pass)" >&2
  exit 1
fi
if [ "$#" -eq 0 ]; then  # the whole suite: also the other Pythons dualpilot runs on (and refuses)
  bash tools/pythons.sh || rc=1
fi
exit "$rc"
