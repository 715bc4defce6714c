#!/usr/bin/env bash
# Installs the Debian packages of the commands that are missing: each argument is COMMAND=PACKAGE[,PACKAGE...].
# The package lists are refreshed only where the install fails without it.
set -euo pipefail
missing=""
for pair in "$@"; do
  command -v "${pair%%=*}" >/dev/null || missing="$missing ${pair#*=}"
done
missing=${missing//,/ }
[ -n "$missing" ] || exit 0
export DEBIAN_FRONTEND=noninteractive
apt-get install -y -qq $missing >/dev/null 2>&1 || { apt-get update -qq && apt-get install -y -qq $missing >/dev/null; }
