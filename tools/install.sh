#!/usr/bin/env bash
# Installs corwa-crown and everything it needs into the current Python environment.
#   torch==2.13.0 : the CPU wheel on local disk (any other version pulls a CUDA build)
#   auto-lirpa 0.3: --no-deps, because its metadata pins torch<1.13; the wheel from PyPI
#                   is first given corrected requirements (tools/repack_auto_lirpa.py:
#                   version 0.3+corwa1, same code), so that pip reports no conflict now
#                   or on any later install
#   the package itself, with its test extras (pytest, the independent vnnlib parser) and the
#   optional Ray backend (so CI tests `corwa batch --backend ray`; 8-35 s, about 240 MB)
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
py="${PYTHON:-python3}"
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT

# pip, quiet.  The one message dropped from its output: a machine whose pip
# configuration lists a file:// index folder lacking a package gets one "Location
# 'file://...' is ignored: it is neither a file nor a directory" warning per package,
# even with --quiet; it says nothing about this project's install.
# PIP_ROOT_USER_ACTION=ignore: CI and these machines install as root on purpose (no venv).
pip_q() {
  PIP_ROOT_USER_ACTION=ignore "$py" -m pip "$@" --quiet --disable-pip-version-check \
    2> >(grep -v -E "^WARNING: Location 'file://[^']*' is ignored: it is neither a file nor a directory\.$" >&2)
}

pip_q install "torch==2.13.0"
pip_q download --no-deps --only-binary=:all: "auto-lirpa==0.3" -d "$tmp/pypi"
"$py" "$here/tools/repack_auto_lirpa.py" "$tmp"/pypi/auto_LiRPA-0.3-*.whl "$tmp/wheel" >/dev/null
pip_q install --no-deps "$tmp"/wheel/auto_LiRPA-0.3+corwa1-*.whl
pip_q install -e "$here[test,ray]"
"$py" -c "import corwa_crown.verify.lirpa_adapter" >/dev/null
echo "corwa-crown installed"
