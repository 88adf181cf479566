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

# idem_yade itself, in editable mode for /usr/bin/python3 (the interpreter YADE runs), so
# that `import idem_yade` and the `idem-yade` command work from any folder and follow this
# checkout. No download: every dependency is a Debian package above (--no-deps), and
# Debian's setuptools builds it (--no-build-isolation). Skipped when already done.
py=/usr/bin/python3
# where /usr/bin/python3 finds the package from outside the checkout (found, not imported: quick)
installed="$(cd / && "$py" -c 'import importlib.util as u, os; s = u.find_spec("idem_yade"); print(os.path.dirname(os.path.dirname(os.path.realpath(s.origin))))' 2>/dev/null || true)"
if [ ! -f "$here/pyproject.toml" ]; then
    :  # only the package list is here yet (docker/Dockerfile's first layer): nothing to install
elif [ "$installed" = "$(realpath "$here")" ] && command -v idem-yade >/dev/null; then
    echo "[setup] idem_yade installed (editable) from $here"
else
    pipflags=(--no-deps --no-build-isolation --break-system-packages --quiet --disable-pip-version-check
              --root-user-action=ignore)
    if [ "$(id -u)" != 0 ]; then pipflags+=(--user); fi
    echo "[setup] installing idem_yade (editable) from $here for $py"
    "$py" -m pip install "${pipflags[@]}" -e "$here"
    (cd / && "$py" -c 'import idem_yade') || { echo "[setup] error: import idem_yade fails after the install" >&2; exit 1; }
fi

if [ -f "$here/pyproject.toml" ]; then
    (cd "$here" && /usr/bin/python3 -m idem_yade warm-up)  # numba kernels into their on-disk cache, once
fi
