#!/usr/bin/env bash
# Installs Debian's Chromium for the browser test (tests/monitor_page.rs), once.
# Idempotent: returns at once when /usr/bin/chromium (or REACT_CHROMIUM) exists.
set -euo pipefail
browser=${REACT_CHROMIUM:-/usr/bin/chromium}
if [ -x "$browser" ]; then
  exit 0
fi
sudo=""
[ "$(id -u)" -eq 0 ] || sudo="sudo"
echo "setup: installing Debian's chromium for the browser test (about a minute)" >&2
# A failed install leaves the other tests to run: only the browser test fails, naming it.
if ! { $sudo apt-get update -qq && DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq chromium; } >&2; then
  echo "setup: warning: could not install chromium; tests/monitor_page.rs will fail" >&2
fi
