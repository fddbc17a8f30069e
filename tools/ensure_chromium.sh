#!/usr/bin/env bash
# The browser tests (tests/web, marker `browser`) drive Debian's Chromium. Installs it when it is
# missing and we may (root with apt); otherwise stops with the command to run.
set -euo pipefail
command -v chromium >/dev/null 2>&1 && exit 0
if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
  echo "installing Debian's chromium for the browser tests (apt-get install chromium)"
  (apt-get update -q && apt-get install -y -q chromium) >/dev/null 2>&1 || {
    echo "could not install Debian's chromium: run  apt-get install -y chromium" >&2; exit 1; }
  exit 0
fi
echo "the browser tests need Chromium: run  sudo apt-get install -y chromium  then 'make test'" >&2
echo "(or 'make test-fast' for the unit tier, which needs no browser)" >&2
exit 1
