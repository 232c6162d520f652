#!/bin/sh
# System packages the test suite needs (Debian/Ubuntu): headless Chromium renders the HTML report,
# PostgreSQL's server binaries run a throwaway database for the shared-study tests. Installs only
# what is missing; uses sudo when not root.
set -e
need=""
command -v chromium >/dev/null 2>&1 || command -v chromium-browser >/dev/null 2>&1 || need="$need chromium"
ls /usr/lib/postgresql/*/bin/initdb >/dev/null 2>&1 || command -v initdb >/dev/null 2>&1 || need="$need postgresql"
[ -z "$need" ] && exit 0
SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
$SUDO apt-get update -qq
DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq $need >/dev/null
