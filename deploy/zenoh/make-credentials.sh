#!/usr/bin/env bash
# Zenoh user/password credentials for every CurvVAE role, generated where missing.
#
#   make-credentials.sh [SYSCONFDIR]        (default /etc/curvvae)
#
# Writes SYSCONFDIR/zenoh/credentials/<role> ("<role>:<password>", one line, 0600) for each
# role of the router's access control (services/router/acl.py), keeps the ones that exist,
# and rebuilds SYSCONFDIR/zenoh/users.txt (the router's dictionary, 0600) from them. The
# units hand each service only its own file, as a systemd credential (LoadCredential=).
# Give the operator's file to the people allowed to move the arm; nobody else needs one.
# Run by scripts/install.sh; packagers run the installed copy on the target, never at build
# time (every site must have its own passwords). Idempotent.
set -euo pipefail
umask 077
SYSCONFDIR=${1:-/etc/curvvae}
ROLES=(model_server planner rt_controller sim_robot operator observer)  # = services/router/acl.py roles()
dir="$SYSCONFDIR/zenoh/credentials"
mkdir -p "$dir"
chmod 0700 "$dir"
made=()
for role in "${ROLES[@]}"; do
    file="$dir/$role"
    if [ ! -s "$file" ]; then
        # 24 random bytes, URL-safe base64 (no ':' so the 'user:password' split stays unambiguous)
        password=$(head -c 24 /dev/urandom | base64 | tr '+/' '-_' | tr -d '=\n')
        printf '%s:%s\n' "$role" "$password" > "$file.tmp"
        chmod 0600 "$file.tmp"
        mv "$file.tmp" "$file"
        made+=("$role")
    fi
done
users="$SYSCONFDIR/zenoh/users.txt"
for role in "${ROLES[@]}"; do cat "$dir/$role"; done > "$users.tmp"
chmod 0600 "$users.tmp"
mv "$users.tmp" "$users"
if [ ${#made[@]} -gt 0 ]; then
    echo "zenoh credentials: new for ${made[*]} in $dir"
else
    echo "zenoh credentials: kept (all ${#ROLES[@]} roles exist in $dir)"
fi
