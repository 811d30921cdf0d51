#!/bin/sh
# The containers' entry point. Started as root (the images' default user), it copies the keys
# mounted read-only under $FEDGRASP_KEYS_IN (default /keys) into $FEDGRASP_KEYS (default /run/keys,
# a tmpfs in compose.yaml), owned by the unprivileged user $FEDGRASP_UID (default 1000, `fedgrasp`)
# and readable by it alone (files 0400, folders 0500), then runs the command as that user. So the
# key files on the host stay readable by their owner only: nobody has to make them readable by
# uid 1000. Started as any other user it runs the command as it is.
set -eu
src=${FEDGRASP_KEYS_IN:-/keys}
dst=${FEDGRASP_KEYS:-/run/keys}
uid=${FEDGRASP_UID:-1000}
if [ "$(id -u)" != 0 ]; then
    exec "$@"
fi
if [ -d "$src" ]; then
    mkdir -p "$dst"
    if [ "$(stat -f -c %T "$dst")" != tmpfs ]; then
        echo "entrypoint: WARNING: $dst is not a tmpfs: the keys' copies are written to the container's disk" >&2
    fi
    cp -R "$src/." "$dst/"
    chown -R "$uid:$uid" "$dst"
    find "$dst" -type d -exec chmod 0500 {} +
    find "$dst" -type f -exec chmod 0400 {} +
fi
home=$(getent passwd "$uid" | cut -d: -f6)
export HOME="${home:-/tmp}"  # Flower keeps a site's state under ~/.flwr
exec setpriv --reuid="$uid" --regid="$uid" --clear-groups -- "$@"
