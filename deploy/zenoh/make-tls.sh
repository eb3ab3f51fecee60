#!/usr/bin/env bash
# Certificates for mutual TLS between the CurvVAE services and their router, made where missing.
#
#   make-tls.sh [--router-name NAME]... [SYSCONFDIR]      (default SYSCONFDIR: /etc/curvvae)
#
# In SYSCONFDIR/zenoh/tls (0755): the site's CA (ca.pem; ca.key 0600) and, for the router and
# every role of the router's access control (services/router/acl.py), <name>.pem (0644: the
# services read it) and <name>.key (0600: each unit gets only its own, as a systemd
# credential). ECDSA P-256; the common name is the role, which is what the access control
# checks. The router's certificate names localhost, 127.0.0.1 and each --router-name (a DNS
# name, or an IP address): every name a client puts in its tls/NAME:7447 endpoint. A router
# certificate that lacks a name asked for is made again, with its old names and the new.
#
# Kept: every file that exists (delete a role's .pem and .key to renew it). ca.key is needed
# only while a certificate is missing: keep it offline afterwards if the site wants.
# Needs openssl. Idempotent.
set -euo pipefail
umask 077
SYSCONFDIR=/etc/curvvae
NAMES=(localhost 127.0.0.1)
while [ $# -gt 0 ]; do
    case "$1" in
        --router-name) NAMES+=("${2:?--router-name needs a host name or address}"); shift ;;
        -h|--help) sed -n '2,/^set -euo/p' "$0" | sed '$d; s/^# \{0,1\}//'; exit 0 ;;
        -*) echo "make-tls.sh: unknown option '$1'" >&2; exit 2 ;;
        *) SYSCONFDIR=$1 ;;
    esac
    shift
done
ROLES=(model_server planner rt_controller sim_robot operator observer recorder)  # = services/router/acl.py roles()
command -v openssl > /dev/null || { echo "make-tls.sh: openssl is needed" >&2; exit 2; }
dir="$SYSCONFDIR/zenoh/tls"
(umask 022; mkdir -p "$dir")
chmod 0755 "$dir"
cd "$dir"
curve=(-newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes)

san() {  # the router's subjectAltName: DNS:... or IP:... for each name
    local out=() n
    for n in "${NAMES[@]}"; do
        if [[ $n =~ ^[0-9.]+$ || $n == *:* ]]; then out+=("IP:$n"); else out+=("DNS:$n"); fi
    done
    (IFS=,; echo "${out[*]}")
}
router_names_ok() {  # every name asked for is in router.pem
    local text n
    text=$(openssl x509 -in router.pem -noout -ext subjectAltName 2>/dev/null) || return 1
    for n in "${NAMES[@]}"; do
        grep -Eq "(DNS:|IP Address:)$(printf '%s' "$n" | sed 's/[.]/[.]/g')(,|$)" <<< "$text" || return 1
    done
}

made=()
if [ ! -s ca.pem ]; then
    openssl req -x509 "${curve[@]}" -keyout ca.key -out ca.pem -days 3650 -subj /CN=curvvae-ca \
        -addext basicConstraints=critical,CA:TRUE -addext keyUsage=critical,keyCertSign,cRLSign 2> /dev/null
    made+=(ca)
fi
if [ -s router.pem ] && ! router_names_ok; then
    # made again with the names it has and the new ones
    for n in $(openssl x509 -in router.pem -noout -ext subjectAltName | tail -n +2 | tr -d ' ' | tr ',' '\n' |
               sed -e 's/^DNS://' -e 's/^IPAddress://'); do
        [[ " ${NAMES[*]} " == *" $n "* ]] || NAMES+=("$n")
    done
    echo "make-tls.sh: router.pem made again, naming ${NAMES[*]}"
    rm -f router.pem router.key
fi
for name in router "${ROLES[@]}"; do
    [ -s "$name.pem" ] && [ -s "$name.key" ] && continue
    [ -s ca.key ] || { echo "make-tls.sh: $dir/ca.key is needed to make $name.pem" >&2; exit 2; }
    if [ "$name" = router ]; then
        ext="subjectAltName=$(san)"$'\n'"extendedKeyUsage=serverAuth"
    else
        ext="extendedKeyUsage=clientAuth"
    fi
    printf 'basicConstraints=CA:FALSE\nkeyUsage=digitalSignature\n%s\n' "$ext" > "$name.ext"
    openssl req "${curve[@]}" -keyout "$name.key" -out "$name.csr" -subj "/CN=$name" 2> /dev/null
    openssl x509 -req -in "$name.csr" -CA ca.pem -CAkey ca.key -CAcreateserial -days 825 \
        -extfile "$name.ext" -out "$name.pem" 2> /dev/null
    rm -f "$name.csr" "$name.ext"
    made+=("$name")
done
chmod 0600 ./*.key
chmod 0644 ./*.pem
if [ ${#made[@]} -gt 0 ]; then
    echo "zenoh tls: new for ${made[*]} in $dir (router names: ${NAMES[*]})"
else
    echo "zenoh tls: kept (the CA, the router and all ${#ROLES[@]} roles exist in $dir)"
fi
