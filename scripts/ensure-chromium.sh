#!/usr/bin/env bash
# Make sure the browser test's Debian packages are installed: chromium and chromium-driver
# (the dashboard's browser test), prometheus (its promtool checks the alerting rules; optional).
# As root it installs what is missing (apt-get update first); otherwise it stops with one line
# naming the packages.
set -euo pipefail
required=(chromium chromium-driver)
optional=(prometheus)
missing() { for p in "$@"; do dpkg-query -W -f='${Status}' "$p" 2>/dev/null \
    | grep -q 'install ok installed' || echo "$p"; done; }
need=$(missing "${required[@]}")
want=$(missing "${optional[@]}")
[ -z "$need$want" ] && exit 0
if [ "$(id -u)" -ne 0 ] || ! command -v apt-get >/dev/null; then
    [ -z "$need" ] && exit 0
    echo "make test needs the Debian packages: $(echo $need) (apt-get install $(echo $need))" >&2
    exit 1
fi
export DEBIAN_FRONTEND=noninteractive
# dpkg's lock may be held by another installer: wait for it rather than fail
apt_get() { apt-get -o DPkg::Lock::Timeout=600 -qq "$@"; }
apt_get update
apt_get install -y --no-install-recommends $need >/dev/null
[ -z "$want" ] || apt_get install -y --no-install-recommends $want >/dev/null \
    || echo "ensure-chromium: optional $(echo $want) not installed (promtool test skips)" >&2
