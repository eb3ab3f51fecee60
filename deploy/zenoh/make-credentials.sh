#!/usr/bin/env bash
# Zenoh user/password credentials for every CurvVAE role, generated where missing.
#
#   make-credentials.sh [SYSCONFDIR]        (default /etc/curvvae)
#
# Writes SYSCONFDIR/zenoh/credentials/<role> ("<role>:<password>", one line, 0600) for each
# role of the router's access control (services/router/acl.py), keeps the ones that exist,
# and rebuilds SYSCONFDIR/zenoh/users.txt (the router's dictionary, 0600) from them. The
# units hand each service only its own file, as a systemd credential (LoadCredential=).
# Also writes SYSCONFDIR/zenoh/operator-client.json5 (0600), a Zenoh client config holding
# the operator's password, where it is missing or the operator's password is new; kept
# otherwise. Give the operator's files only to the people allowed to move the arm.
# Run by scripts/install.sh; packagers run the installed copy on the target, never at build
# time (every site must have its own passwords). Idempotent.
set -euo pipefail
umask 077
SYSCONFDIR=${1:-/etc/curvvae}
ROLES=(model_server planner rt_controller sim_robot operator observer recorder)  # = services/router/acl.py roles()
dir="$SYSCONFDIR/zenoh/credentials"
(umask 022; mkdir -p "$SYSCONFDIR/zenoh")  # the router reads its access control in there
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

client="$SYSCONFDIR/zenoh/operator-client.json5"
if [ ! -s "$client" ] || [[ " ${made[*]-} " == *" operator "* ]]; then
    password=$(cut -d: -f2- "$dir/operator")
    cat > "$client.tmp" <<JSON5
// The operator's Zenoh client config, with the operator's password (0600): for
// 'curvvae send --zenoh-config-file' and zenoh's own tools ('z_put -c'). Written by
// make-credentials.sh where missing or when the operator's password is new; kept otherwise.
{
  mode: "client",
  connect: { endpoints: ["tcp/127.0.0.1:7447"] },
  scouting: { multicast: { enabled: false } },
  transport: { auth: { usrpwd: { user: "operator", password: "$password" } } },
}
JSON5
    chmod 0600 "$client.tmp"
    mv "$client.tmp" "$client"
    made+=("operator-client.json5")
fi
if [ ${#made[@]} -gt 0 ]; then
    echo "zenoh credentials: new for ${made[*]} in $SYSCONFDIR/zenoh"
else
    echo "zenoh credentials: kept (all ${#ROLES[@]} roles exist in $dir)"
fi
