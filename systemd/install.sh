#!/bin/sh
# Install the gangue appliance as a package would (run as root, or with DESTDIR to stage a package).
#
#   sudo make install                      # or: sudo systemd/install.sh
#   sudo gangue-<version>/systemd/install.sh   # from the offline bundle of `make dist`: no network needed
#   make install DESTDIR=/tmp/stage        # staged tree only (no venv, no systemctl), for packaging
#   sudo systemctl enable --now gangue
#
# From the source tree the venv is installed from the package index; from a bundle (a wheelhouse/ next
# to systemd/) from its wheels only (pip --no-index). The venv sees the system's site packages: Debian's
# python3-gi with gir1.2-aravis-0.8 gives GenICam cameras, so PYTHON must be the python3 they are for.
#
# Places:
#   /opt/gangue/                       the application in its own venv (skipped with DESTDIR or NO_VENV=1)
#   /usr/lib/systemd/system/gangue.service
#   /usr/lib/systemd/system/gangue-failed.service, /usr/lib/gangue/gangue-failed   its OnFailure= handler
#   /usr/lib/sysusers.d/gangue.conf    the gangue user (member of video)
#   /usr/lib/tmpfiles.d/gangue.conf    /var/lib/gangue/{state,spool}, /etc/gangue
#   /etc/gangue/appliance.yaml         from config/appliance.example.yaml (an existing one is kept; the
#                                      new default goes next to it as appliance.yaml.new)
#   /etc/gangue/modbus_map.yaml, gangue.dbc   the PLC contract files the configuration refers to
#   /usr/share/gangue/models/          ONNX models, manifest and licence (checked at every start)
#   /usr/share/gangue/constraints.txt  the exact dependency versions the tests passed with (pip -c)
#   /usr/share/doc/gangue/         README.md and docs/*.md (the README's links resolve there)
set -eu
SRC=$(cd "$(dirname "$0")/.." && pwd)
DESTDIR=${DESTDIR:-}
PREFIX=${PREFIX:-/opt/gangue}
PYTHON=${PYTHON:-python3}
NO_VENV=${NO_VENV:-}
UNITDIR=/usr/lib/systemd/system
ETC=/etc/gangue
SHARE=/usr/share/gangue
WHEELHOUSE="$SRC/wheelhouse"

if [ -z "$DESTDIR" ] && [ -z "$NO_VENV" ] && [ -d "$WHEELHOUSE" ]; then
    # Compiled wheels (numpy, OpenCV, ONNX Runtime) run on the Python and machine they were built for.
    want=$(cat "$WHEELHOUSE/TARGET")
    have=$("$PYTHON" -c 'import platform, sys; print(f"cp{sys.version_info.major}{sys.version_info.minor} {platform.machine()}")')
    if [ "$want" != "$have" ]; then
        echo "error: $WHEELHOUSE holds wheels for $want, but $PYTHON is $have (build the bundle on a machine like this one)" >&2
        exit 1
    fi
fi

inst() { # mode src dest
    install -D -m "$1" "$2" "$DESTDIR$3"
    echo "installed $DESTDIR$3"
}

unit_tmp=$(mktemp)
trap 'rm -f "$unit_tmp"' EXIT
sed "s#^ExecStart=/opt/gangue/bin/gangue#ExecStart=$PREFIX/bin/gangue#" "$SRC/systemd/gangue.service" >"$unit_tmp"
inst 0644 "$unit_tmp" "$UNITDIR/gangue.service"
inst 0644 "$SRC/systemd/gangue-failed.service" "$UNITDIR/gangue-failed.service"
inst 0755 "$SRC/systemd/gangue-failed" /usr/lib/gangue/gangue-failed
inst 0644 "$SRC/systemd/gangue.sysusers" /usr/lib/sysusers.d/gangue.conf
inst 0644 "$SRC/systemd/gangue.tmpfiles" /usr/lib/tmpfiles.d/gangue.conf
inst 0644 "$SRC/config/modbus_map.yaml" "$ETC/modbus_map.yaml"
inst 0644 "$SRC/config/gangue.dbc" "$ETC/gangue.dbc"
for f in "$SRC"/models/manifest.json "$SRC"/models/*.onnx "$SRC"/models/LICENSE* "$SRC"/models/README.md; do
    [ -e "$f" ] && inst 0644 "$f" "$SHARE/models/$(basename "$f")"
done
# The superpoint+superglue backend's models (the training checkpoints stay in the source tree).
for f in "$SRC"/models/superpoint-superglue/manifest.json "$SRC"/models/superpoint-superglue/*.onnx \
    "$SRC"/models/superpoint-superglue/README.md; do
    [ -e "$f" ] && inst 0644 "$f" "$SHARE/models/superpoint-superglue/$(basename "$f")"
done
inst 0644 "$SRC/README.md" /usr/share/doc/gangue/README.md
for f in "$SRC"/docs/*.md; do
    inst 0644 "$f" "/usr/share/doc/gangue/docs/$(basename "$f")"
done
inst 0644 "$SRC/constraints.txt" "$SHARE/constraints.txt"

conf_tmp=$(mktemp)
sed "s#^\( *models_dir:\) \.\./models#\1 $SHARE/models#" "$SRC/config/appliance.example.yaml" >"$conf_tmp"
if [ -e "$DESTDIR$ETC/appliance.yaml" ]; then
    inst 0644 "$conf_tmp" "$ETC/appliance.yaml.new"
    echo "kept the existing $DESTDIR$ETC/appliance.yaml; compare it with appliance.yaml.new"
else
    inst 0644 "$conf_tmp" "$ETC/appliance.yaml"
fi
rm -f "$conf_tmp"

if [ -n "$DESTDIR" ] || [ -n "$NO_VENV" ]; then
    echo "staged only: install the application on the target with"
    echo "  $PYTHON -m venv --system-site-packages $PREFIX &&"
    echo "  $PREFIX/bin/pip install --no-index --find-links WHEELHOUSE -c $SHARE/constraints.txt gangue-appliance"
    echo "  (WHEELHOUSE: the wheelhouse/ of the bundle of \`make dist\`)"
    exit 0
fi
if ! test -x "$PREFIX/bin/python"; then
    "$PYTHON" -m venv --system-site-packages "$PREFIX" || {
        echo "error: $PYTHON -m venv failed (Debian: the python3-venv package)" >&2
        exit 1
    }
fi
# The exact versions the tests passed with (constraints.txt, `make lock`), not whatever is newest today;
# they go into the venv ahead of any the system has.
if [ -d "$WHEELHOUSE" ]; then
    "$PREFIX/bin/pip" install -q --no-index --find-links "$WHEELHOUSE" -c "$SRC/constraints.txt" --upgrade \
        "$WHEELHOUSE"/gangue_appliance-*.whl
else
    "$PREFIX/bin/pip" install -q --upgrade pip
    "$PREFIX/bin/pip" install -q -c "$SRC/constraints.txt" "$SRC"
fi
echo "installed the application into $PREFIX"
if "$PREFIX/bin/python" -c 'import gi; gi.require_version("Aravis", "0.8"); from gi.repository import Aravis' 2>/dev/null; then
    echo "GenICam cameras: Aravis 0.8 through the system's python3-gi"
else
    echo "note: no GenICam cameras (camera.backend: aravis): install Debian's python3-gi and gir1.2-aravis-0.8"
    echo "      for $PYTHON, then run this again; V4L2 cameras work without them"
fi
if command -v systemd-sysusers >/dev/null 2>&1; then systemd-sysusers /usr/lib/sysusers.d/gangue.conf; fi
if command -v systemd-tmpfiles >/dev/null 2>&1; then systemd-tmpfiles --create /usr/lib/tmpfiles.d/gangue.conf; fi
if [ -d /run/systemd/system ]; then systemctl daemon-reload; fi
echo "next: edit $ETC/appliance.yaml (PLC address, camera, calibration.file), set the PLC network in"
echo "      'systemctl edit gangue' (IPAddressAllow=), then: systemctl enable --now gangue"
