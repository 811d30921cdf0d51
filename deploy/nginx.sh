#!/bin/sh
# nginx for the server's proxy (server/proxy.py): nothing to do when one is on PATH, in /usr/sbin or
# already in DIR; else Debian's nginx package is downloaded (apt-get download: no root needed) and its
# one binary unpacked into DIR. Usage: deploy/nginx.sh DIR   (the Makefile passes .venv/bin)
set -eu
dest=$1
if command -v nginx >/dev/null 2>&1 || [ -x /usr/sbin/nginx ] || [ -x "$dest/nginx" ]; then
    exit 0
fi
if ! command -v apt-get >/dev/null 2>&1 || ! command -v dpkg-deb >/dev/null 2>&1; then
    echo "nginx not found: install it (the server's public port is an nginx proxy), or set FEDGRASP_NGINX" >&2
    exit 1
fi
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
sandbox=""
[ "$(id -u)" = 0 ] && sandbox="-o APT::Sandbox::User=root"  # apt's _apt user cannot write to our folder
if ! (cd "$tmp" && apt-get download -qq $sandbox nginx >/dev/null); then
    echo "nginx not found and 'apt-get download nginx' failed: install nginx, or set FEDGRASP_NGINX" >&2
    exit 1
fi
dpkg-deb -x "$tmp"/nginx_*.deb "$tmp/root"
install -m 755 "$tmp/root/usr/sbin/nginx" "$dest/nginx.tmp"
mv "$dest/nginx.tmp" "$dest/nginx"
"$dest/nginx" -v
