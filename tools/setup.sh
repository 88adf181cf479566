#!/usr/bin/env bash
# Install everything idem_yade needs on Debian 12 (bookworm), as root.
# Reads the package list from debian-packages.txt (the same file docker/Dockerfile reads).
# Idempotent: does nothing when every package is already installed.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
mapfile -t pkgs < <(grep -v '^\s*#' "$here/debian-packages.txt" | sed 's/\s.*//' | grep -v '^$')
missing=()
for p in "${pkgs[@]}"; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if ((${#missing[@]})); then
    echo "[setup] installing ${#missing[@]} Debian packages: ${missing[*]}"
    SUDO=""
    if [ "$(id -u)" != 0 ]; then SUDO=sudo; fi
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}"
else
    echo "[setup] all ${#pkgs[@]} Debian packages present"
fi
(cd "$here" && /usr/bin/python3 -m idem_yade warm-up)  # numba kernels into their on-disk cache, once
