#!/usr/bin/env bash
# Installs corwa-crown and everything it needs into the current Python environment.
#   torch==2.13.0 : the CPU wheel on local disk (any other version pulls a CUDA build)
#   auto-lirpa 0.3: --no-deps, because its metadata pins torch<1.13
#   the package itself, with its test extras (pytest, the independent vnnlib parser) and the
#   optional Ray backend (so CI tests `corwa batch --backend ray`; 8-35 s, about 240 MB)
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
py="${PYTHON:-python3}"
"$py" -m pip install --quiet --disable-pip-version-check "torch==2.13.0"
"$py" -m pip install --quiet --disable-pip-version-check --no-deps "auto-lirpa==0.3"
"$py" -m pip install --quiet --disable-pip-version-check -e "$here[test,ray]"
"$py" -c "import corwa_crown.verify.lirpa_adapter" >/dev/null
echo "corwa-crown installed"
