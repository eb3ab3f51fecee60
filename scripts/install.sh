#!/usr/bin/env bash
# Install the CurvVAE services for systemd: a virtual environment, the units, the config.
#
#   sudo scripts/install.sh                      # /opt/curvvae, /etc/curvvae, /usr/local/lib/systemd/system
#   sudo systemctl enable --now curvvae.target   # then: systemctl status 'curvvae-*'
#
# Options (docs/deployment.md has the whole story):
#   --prefix DIR        the virtual environment (DIR/bin/curvvae-*)         [/opt/curvvae]
#   --sysconfdir DIR    TOML settings, env files, Zenoh ACL and credentials [/etc/curvvae]
#   --unitdir DIR       systemd units and their drop-ins       [/usr/local/lib/systemd/system]
#                       (not /etc/systemd/system: that is where systemctl mask and edit write)
#   --sysusersdir DIR   the sysusers.d entry of the 'curvvae' user          [/etc/sysusers.d]
#   --root DIR          stage everything under DIR (packaging, DESTDIR); the paths written into
#                       the files stay the runtime ones (--prefix etc., without DIR); implies
#                       --no-user --no-systemctl
#   --zenoh-auth MODE   how services prove who they are to the router: usrpwd (generated
#                       passwords) or mtls (certificates in SYSCONFDIR/zenoh/tls, made by
#                       PREFIX/share/curvvae/make-tls.sh or copied from the CA's host)  [usrpwd]
#   --venv-from DIR     use an existing virtual environment (e.g. a checkout's .venv) instead of
#                       building one: PREFIX/bin gets small exec shims into DIR/bin
#   --python PYTHON     interpreter for the new environment                  [python3]
#   --no-credentials    do not generate passwords (packagers: run
#                       PREFIX/share/curvvae/make-credentials.sh on the target instead; a host
#                       without the router: copy its own password from the router's host)
#   --no-user           do not create the 'curvvae' system user
#   --no-systemctl      do not run 'systemctl daemon-reload'
#
# Idempotent: units, drop-ins, the environment and PREFIX/share are replaced; settings and the
# router's ACL that you changed are kept (the shipped version is written next to them as
# *.new); secrets are never touched once they exist (passwords, operator-client.json5,
# certificates and keys).
set -euo pipefail
REPO=$(cd "$(dirname "$0")/.." && pwd)

PREFIX=/opt/curvvae
SYSCONFDIR=/etc/curvvae
UNITDIR=/usr/local/lib/systemd/system
SYSUSERSDIR=/etc/sysusers.d
ROOT=
AUTH=usrpwd
VENV_FROM=
PYTHON=${PYTHON:-python3}
CREDENTIALS=1
MAKE_USER=1
SYSTEMCTL=1

usage() { sed -n '2,/^set -euo/p' "$0" | sed '$d; s/^# \{0,1\}//'; }
die() { echo "install.sh: $*" >&2; exit 2; }
while [ $# -gt 0 ]; do
    case "$1" in
        --prefix) PREFIX=${2:?}; shift ;;
        --sysconfdir) SYSCONFDIR=${2:?}; shift ;;
        --unitdir) UNITDIR=${2:?}; shift ;;
        --sysusersdir) SYSUSERSDIR=${2:?}; shift ;;
        --root) ROOT=${2:?}; shift ;;
        --zenoh-auth) AUTH=${2:?}; shift ;;
        --venv-from) VENV_FROM=${2:?}; shift ;;
        --python) PYTHON=${2:?}; shift ;;
        --no-credentials) CREDENTIALS=0 ;;
        --no-user) MAKE_USER=0 ;;
        --no-systemctl) SYSTEMCTL=0 ;;
        -h|--help) usage; exit 0 ;;
        *) die "unknown option '$1' (see --help)" ;;
    esac
    shift
done
case "$AUTH" in usrpwd|mtls) ;; *) die "--zenoh-auth must be usrpwd or mtls, not '$AUTH'" ;; esac
for d in "$PREFIX" "$SYSCONFDIR" "$UNITDIR" "$SYSUSERSDIR"; do
    case "$d" in /*) ;; *) die "paths must be absolute: '$d'" ;; esac
done
if [ -n "$ROOT" ]; then
    ROOT=$(mkdir -p "$ROOT" && cd "$ROOT" && pwd)
    MAKE_USER=0
    SYSTEMCTL=0
fi
D_PREFIX=$ROOT$PREFIX D_SYSCONF=$ROOT$SYSCONFDIR D_UNITDIR=$ROOT$UNITDIR
SERVICES=(router model_server sim_robot rt_controller planner console recorder)   # settings sections
unit_of() { echo "curvvae-${1//_/-}"; }                           # model_server -> curvvae-model-server
role_of() { if [ "$1" = console ]; then echo operator; else echo "$1"; fi; }  # its Zenoh identity
note() { echo "install.sh: $*"; }

# Paths inside shipped files are the defaults; write the chosen ones. Settings files also get
# the loopback endpoint of the auth mode (their `listen =` / `connect =` lines): the router's
# endpoints are always set in router.toml, and a drop-in never overrides them.
render() {  # render SRC DEST [AUTH]
    local endpoint=tcp/127.0.0.1:7447
    if [ "${3:-usrpwd}" = mtls ]; then endpoint=tls/localhost:7447; fi
    sed -e "s|/opt/curvvae|$PREFIX|g" -e "s|/etc/curvvae|$SYSCONFDIR|g" \
        -e "/^\(listen\|connect\) = /s|tcp/127\.0\.0\.1:7447|$endpoint|g" "$1" > "$2"
}
other_auth() { if [ "$AUTH" = mtls ]; then echo usrpwd; else echo mtls; fi; }
# Settings belong to the site: a file that exists and is not a shipped version (of either auth
# mode: switching modes replaces what nobody changed) is kept, the shipped one written next to
# it as *.new.
site_file() {  # site_file DEST SRC_USRPWD SRC_MTLS
    local dest=$1 src_usrpwd=$2 src_mtls=$3 ours other src_other
    ours=$(mktemp)
    if [ "$AUTH" = mtls ]; then render "$src_mtls" "$ours" mtls; src_other=$src_usrpwd
    else render "$src_usrpwd" "$ours" usrpwd; src_other=$src_mtls; fi
    chmod 0644 "$ours"
    if [ -e "$dest" ] && cmp -s "$ours" "$dest"; then
        rm -f "$ours"
        return
    fi
    if [ -e "$dest" ]; then
        other=$(mktemp)
        render "$src_other" "$other" "$(other_auth)"
        if ! cmp -s "$other" "$dest"; then
            rm -f "$other"
            mv "$ours" "$dest.new"
            note "kept $dest (yours); the shipped version is $dest.new"
            return
        fi
        rm -f "$other"
    fi
    mv "$ours" "$dest"
}

# --- 1. the environment -------------------------------------------------------------------
SCRIPTS=(curvvae curvvae-router curvvae-model-server curvvae-sim-robot curvvae-rt-controller curvvae-planner
         curvvae-console curvvae-recorder)
mkdir -p "$D_PREFIX/bin"
if [ -n "$VENV_FROM" ]; then
    VENV_FROM=$(cd "$VENV_FROM" && pwd)
    for s in "${SCRIPTS[@]}"; do
        [ -x "$VENV_FROM/bin/$s" ] || die "$VENV_FROM/bin/$s not found: is it this project's environment?"
        printf '#!/bin/sh\n# scripts/install.sh --venv-from: run the console script of that environment\nexec %q "$@"\n' \
            "$VENV_FROM/bin/$s" > "$D_PREFIX/bin/$s"
        chmod 0755 "$D_PREFIX/bin/$s"
    done
    note "environment: shims in $D_PREFIX/bin -> $VENV_FROM"
else
    [ -x "$D_PREFIX/bin/python" ] || "$PYTHON" -m venv "$D_PREFIX"
    # compiled below, once, with the runtime paths (pip would compile with the staging ones)
    pip_args=(--disable-pip-version-check -q --no-compile -c "$REPO/constraints.txt")
    if [ -d /opt/wheels ]; then pip_args+=(--find-links /opt/wheels); fi
    # build from a copy: setuptools writes build/ and *.egg-info next to the sources it builds
    src=$(mktemp -d)
    trap 'rm -rf "$src"' EXIT
    tar -C "$REPO" --exclude=./.git --exclude=./.venv --exclude=./runs --exclude=./build --exclude='*.egg-info' \
        -cf - . | tar -C "$src" -xf -
    "$D_PREFIX/bin/python" -m pip install "${pip_args[@]}" "$src"
    # the same version number must still mean this checkout's code
    "$D_PREFIX/bin/python" -m pip install "${pip_args[@]}" --no-deps --force-reinstall "$src"
    # the units make PREFIX read-only (ProtectSystem=strict): compile now, not at every start
    strip=(); if [ -n "$ROOT" ]; then strip=(-s "$ROOT" -p /); fi   # tracebacks name the runtime paths
    "$D_PREFIX/bin/python" -m compileall -q -j 0 "${strip[@]}" "$D_PREFIX/lib" > /dev/null || true
    if [ -n "$ROOT" ]; then  # staged: the scripts must name the interpreter where it will run
        grep -lI "^#!$D_PREFIX/bin/" "$D_PREFIX"/bin/* 2>/dev/null | while read -r f; do
            sed -i "1s|^#!$D_PREFIX/bin/|#!$PREFIX/bin/|" "$f"
        done
        sed -i "s|$D_PREFIX|$PREFIX|g" "$D_PREFIX"/bin/activate* 2>/dev/null || true
    fi
    note "environment: $D_PREFIX ($("$D_PREFIX/bin/python" -c 'import curvvae; print("curvvae", curvvae.__version__)'))"
fi
rm -rf "$D_PREFIX/share/curvvae"  # ours alone, replaced whole: nothing of an earlier version stays
mkdir -p "$D_PREFIX/share/curvvae/zenoh" "$D_PREFIX/share/doc/curvvae"
install -m 0644 "$REPO"/deploy/zenoh/*.json5 "$D_PREFIX/share/curvvae/zenoh/"
for f in make-credentials.sh make-tls.sh; do  # their default SYSCONFDIR is this install's
    render "$REPO/deploy/zenoh/$f" "$D_PREFIX/share/curvvae/$f"
    chmod 0755 "$D_PREFIX/share/curvvae/$f"
done
install -m 0644 "$REPO/docs/deployment.md" "$D_PREFIX/share/doc/curvvae/deployment.md"

# --- 2. units -------------------------------------------------------------------------------
mkdir -p "$D_UNITDIR/curvvae-.service.d"
for f in "$REPO"/deploy/systemd/*.service "$REPO"/deploy/systemd/*.target; do
    render "$f" "$D_UNITDIR/$(basename "$f")"
    chmod 0644 "$D_UNITDIR/$(basename "$f")"
done
for f in "$REPO"/deploy/systemd/curvvae-.service.d/*.conf; do
    render "$f" "$D_UNITDIR/curvvae-.service.d/$(basename "$f")"
    chmod 0644 "$D_UNITDIR/curvvae-.service.d/$(basename "$f")"
done
for svc in "${SERVICES[@]}"; do  # the mutual TLS drop-ins, or none
    dropin="$D_UNITDIR/$(unit_of "$svc").service.d/50-zenoh-mtls.conf"
    if [ "$AUTH" = mtls ]; then
        mkdir -p "$(dirname "$dropin")"
        tls="$SYSCONFDIR/zenoh/tls" role=$(role_of "$svc")
        if [ "$svc" = router ]; then secret=CURVVAE_ZENOH_AUTH_DICTIONARY_FILE=
        else secret=CURVVAE_ZENOH_CREDENTIALS_FILE=; fi
        cat > "$dropin" <<EOF
# Written by scripts/install.sh --zenoh-auth mtls: this unit proves who it is with its
# certificate (CN=$role, signed by the site's CA) instead of a password. The private key
# reaches it as a credential. Endpoints are not set here: they are in $SYSCONFDIR/*.toml
# (tls/localhost:7447) and, on a host without the router, in $SYSCONFDIR/curvvae.env.
[Service]
LoadCredential=
LoadCredential=zenoh-tls-key:$tls/$role.key
Environment=$secret
Environment=CURVVAE_ZENOH_TLS_ROOT_CA=$tls/ca.pem CURVVAE_ZENOH_TLS_CERT=$tls/$role.pem
Environment=CURVVAE_ZENOH_TLS_KEY=%d/zenoh-tls-key CURVVAE_ZENOH_TLS_MTLS=true
EOF
        chmod 0644 "$dropin"
    elif [ -e "$dropin" ]; then
        rm -f "$dropin"
        rmdir "$(dirname "$dropin")" 2>/dev/null || true
    fi
done
# a copy in /etc/systemd/system wins over this one, and cannot be masked
for f in "$ROOT/etc/systemd/system"/curvvae-*.service "$ROOT/etc/systemd/system/curvvae.target"; do
    if [ "$D_UNITDIR" != "$ROOT/etc/systemd/system" ] && [ -f "$f" ] && [ ! -L "$f" ]; then
        note "warning: $f overrides the unit installed in $UNITDIR: remove it (systemctl edit is the way to change a unit)"
    fi
done
mkdir -p "$ROOT$SYSUSERSDIR"
install -m 0644 "$REPO/deploy/systemd/curvvae.sysusers" "$ROOT$SYSUSERSDIR/curvvae.conf"
note "units: $D_UNITDIR (curvvae.target, ${#SERVICES[@]} services, zenoh auth $AUTH)"

# --- 3. settings, access control, credentials -------------------------------------------------
mkdir -p "$D_SYSCONF/zenoh"
for svc in "${SERVICES[@]}"; do
    site_file "$D_SYSCONF/$svc.toml" "$REPO/deploy/config/$svc.toml" "$REPO/deploy/config/$svc.toml"
done
site_file "$D_SYSCONF/curvvae.env" "$REPO/deploy/config/curvvae.env" "$REPO/deploy/config/curvvae.env"
site_file "$D_SYSCONF/zenoh/router.json5" "$REPO/deploy/zenoh/router-usrpwd.json5" "$REPO/deploy/zenoh/router-mtls.json5"
if [ "$AUTH" = usrpwd ]; then
    if [ "$CREDENTIALS" = 1 ]; then
        bash "$REPO/deploy/zenoh/make-credentials.sh" "$D_SYSCONF"
    else
        note "no passwords generated: run $PREFIX/share/curvvae/make-credentials.sh on the target" \
             "(or copy this host's own from the router's host)"
    fi
else
    missing=()
    for f in ca.pem $(for s in "${SERVICES[@]}"; do r=$(role_of "$s"); echo "$r.pem $r.key"; done | sort -u); do
        [ -e "$D_SYSCONF/zenoh/tls/$f" ] || missing+=("$f")
    done
    if [ ${#missing[@]} -gt 0 ]; then
        note "mutual TLS: not in $SYSCONFDIR/zenoh/tls/ yet: ${missing[*]} (make them with" \
             "$PREFIX/share/curvvae/make-tls.sh, or copy a unit's from the host that has the CA)"
    fi
fi

# --- 4. the user, systemd ---------------------------------------------------------------------
if [ "$MAKE_USER" = 1 ] && ! getent passwd curvvae > /dev/null; then
    if command -v systemd-sysusers > /dev/null; then
        systemd-sysusers "$SYSUSERSDIR/curvvae.conf"
    else
        useradd --system --home-dir /var/lib/curvvae --no-create-home --shell /usr/sbin/nologin curvvae
    fi
    note "created the system user curvvae"
fi
if [ "$SYSTEMCTL" = 1 ] && [ -d /run/systemd/system ]; then
    systemctl daemon-reload
fi
note "done. Start with: systemctl enable --now curvvae.target"
