#!/usr/bin/env bash
# Set up diffrad from a fresh clone: a libLLVM >= 16 for Dr.Jit (Debian: libllvm19), then
# .venv with the pinned dependencies. Idempotent: a second run only checks.
set -euo pipefail
cd "$(dirname "$0")/.."

SUDO=""
if [ "$(id -u)" -ne 0 ]; then SUDO="sudo"; fi

apt_install() {
  if ! command -v apt-get >/dev/null 2>&1; then
    echo "setup: install $* with your package manager (no apt-get here)" >&2
    exit 1
  fi
  $SUDO apt-get install -y -q "$@" >/dev/null 2>&1 ||
    { $SUDO apt-get update -q >/dev/null && $SUDO apt-get install -y -q "$@" >/dev/null; }
}

PYTHON=${PYTHON:-python3}
if ! command -v "$PYTHON" >/dev/null 2>&1; then apt_install python3 python3-venv; fi

# Dr.Jit's LLVM backend needs libLLVM >= 16; Debian 12's default LLVM 15 aborts.
if ! "$PYTHON" diffrad/_core/_llvm.py >/dev/null; then
  echo "setup: installing libllvm19 (Dr.Jit needs libLLVM >= 16)" >&2
  apt_install libllvm19
  "$PYTHON" diffrad/_core/_llvm.py >/dev/null || { "$PYTHON" diffrad/_core/_llvm.py >&2; exit 1; }
fi

if [ ! -x .venv/bin/python ]; then
  "$PYTHON" -m venv .venv 2>/dev/null || { apt_install python3-venv && "$PYTHON" -m venv .venv; }
fi

# Reinstall only when the dependency list changed.
stamp=.venv/.diffrad-installed
want=$(sha256sum pyproject.toml | cut -d' ' -f1)
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  echo "setup: installing Python dependencies into .venv" >&2
  .venv/bin/python -m pip install -q --disable-pip-version-check --upgrade pip >/dev/null
  .venv/bin/python -m pip install -q --disable-pip-version-check -e ".[dev]"
  echo "$want" >"$stamp"
fi
