#!/bin/sh
# Installs what the browser tests need (tests/test_server_browser.py):
# Debian's chromium and playwright-core (no browser download) in .ci/node/.
# The tests skip with a clear reason when /usr/bin/chromium is absent.
set -eu
here=$(cd "$(dirname "$0")" && pwd)
if ! command -v chromium >/dev/null 2>&1; then
    apt-get update
    DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends chromium
fi
mkdir -p "$here/node"
cd "$here/node"
[ -f package.json ] || echo '{"name": "hil-browser-tests", "private": true}' > package.json
PLAYWRIGHT_SKIP_BROWSER_DOWNLOAD=1 npm install --no-audit --no-fund --silent playwright-core@1
echo "chromium: $(command -v chromium); playwright-core in $here/node/node_modules"
