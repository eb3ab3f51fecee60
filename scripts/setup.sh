#!/usr/bin/env bash
# Set up a fresh machine: a virtual environment in .venv with the project and its test tools, and, as root
# on Debian/Ubuntu, the system programs some tests drive (without them those tests skip, naming them).
# Idempotent; torch is held at the CPU build by constraints.txt so nothing can pull a CUDA build.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}

# program -> Debian package: Prometheus and promtool (tests/deploy: the shipped scrape config, alert rules and
# dashboards), chromium and its chromedriver (tests/services/console: the console in a real browser), openssl
# (the mutual-TLS checklist), ip (two-host tests in network namespaces), systemd-analyze (the units' syntax),
# setpriv (the units' sandbox emulation)
declare -A packages=([prometheus]=prometheus [promtool]=prometheus [chromium]=chromium
                     [chromedriver]=chromium-driver [openssl]=openssl [ip]=iproute2 [systemd-analyze]=systemd
                     [setpriv]=util-linux)
missing=()
for program in "${!packages[@]}"; do
    command -v "$program" > /dev/null || missing+=("${packages[$program]}")
done
if [ ${#missing[@]} -gt 0 ]; then
    mapfile -t missing < <(printf '%s\n' "${missing[@]}" | sort -u)
    if [ "$(id -u)" = 0 ] && command -v apt-get > /dev/null; then
        echo "installing ${missing[*]} (apt-get)"
        apt-get install -y -q --no-install-recommends "${missing[@]}" > /dev/null ||
            { apt-get update -q > /dev/null && apt-get install -y -q --no-install-recommends "${missing[@]}" > /dev/null; }
    else
        echo "note: some tests skip without the Debian packages ${missing[*]}; to run them: sudo apt-get install ${missing[*]}" >&2
    fi
fi

if [ ! -x .venv/bin/python ]; then
    "$PYTHON" -m venv .venv
fi
pip_args=(--disable-pip-version-check -q -c constraints.txt)
# Where this machine keeps wheels on disk (the CPU torch build), use them.
if [ -d /opt/wheels ]; then pip_args+=(--find-links /opt/wheels); fi
.venv/bin/python -m pip install "${pip_args[@]}" -e '.[test]'
.venv/bin/python - <<'PY'
import torch, curvvae
print(f"curvvae {curvvae.__version__} ready (torch {torch.__version__})")
PY
