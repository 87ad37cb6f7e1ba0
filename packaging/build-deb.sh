#!/usr/bin/env bash
# Build dist/palletd_<version>_<arch>.deb: the application in its own virtual
# environment under /opt/palletd/venv, the config as a conffile, the unit, the
# udev rule. Usage: packaging/build-deb.sh [OUTDIR]    (`make deb` runs it)
#
# How the venv gets to /opt/palletd/venv without building in /opt: venvs are
# not relocatable only because of absolute paths written into a few text
# files (script shebangs, activate scripts, pyvenv.cfg's `command`) and into
# bytecode (co_filename). So the venv is created in a staging directory at
# STAGE/opt/palletd/venv, installed with --no-compile, then every text file
# that mentions STAGE has the prefix cut, and bytecode is compiled afterwards
# with compileall -s STAGE -p / so tracebacks name /opt/palletd/... . The
# build fails if STAGE is still mentioned anywhere in the tree.
#
# The venv is created by Debian's own /usr/bin/python3.11 (TARGET_PYTHON), so
# bin/python links to the interpreter the package depends on and pyvenv.cfg
# says home = /usr/bin. Wheels for the project and every dependency are built
# or fetched first by BUILD_PYTHON (the dev .venv; same Python minor, so an
# sdist such as systemd-python is compiled against headers that are ABI-equal),
# then installed offline from that wheelhouse into the staged venv with
# `pip --python`, so the target venv needs neither pip nor ensurepip.
#
# Environment: TARGET_PYTHON (/usr/bin/python3.11), BUILD_PYTHON (.venv/bin/python
# or python3), DEB_COMPRESSION (zstd; xz for the smallest file, none to test fast).
set -euo pipefail

REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
OUTDIR="$(mkdir -p "${1:-$REPO/dist}" && cd "${1:-$REPO/dist}" && pwd)"
TARGET_PYTHON="${TARGET_PYTHON:-/usr/bin/python3.11}"
if [ -z "${BUILD_PYTHON:-}" ]; then
    if [ -x "$REPO/.venv/bin/python" ]; then BUILD_PYTHON="$REPO/.venv/bin/python"; else BUILD_PYTHON=python3; fi
fi
DEB_COMPRESSION="${DEB_COMPRESSION:-zstd}"
PREFIX=/opt/palletd
VENV_PATH=$PREFIX/venv

die() { echo "build-deb: $*" >&2; exit 1; }
step() { echo "build-deb: $*" >&2; }

command -v dpkg-deb >/dev/null || die "dpkg-deb not found (Debian package dpkg)"
[ -x "$TARGET_PYTHON" ] || die "$TARGET_PYTHON not found: the package runs on Debian's python3.11 (apt-get install python3.11)"
target_minor="$("$TARGET_PYTHON" -c 'import sys; print("%d.%d" % sys.version_info[:2])')"
build_minor="$("$BUILD_PYTHON" -c 'import sys; print("%d.%d" % sys.version_info[:2])')"
[ "$target_minor" = "$build_minor" ] || die "BUILD_PYTHON is $build_minor, TARGET_PYTHON $target_minor: wheels must match"
"$BUILD_PYTHON" -c 'import sys, pip; v = tuple(int(x) for x in pip.__version__.split(".")[:2]); sys.exit(v < (22, 3))' \
    || die "$BUILD_PYTHON needs pip >= 22.3 (pip --python)"

version="$("$BUILD_PYTHON" -c 'import tomllib, sys; print(tomllib.load(open(sys.argv[1], "rb"))["project"]["version"])' \
    "$REPO/pyproject.toml")"
arch="$(dpkg --print-architecture)"
deb="$OUTDIR/palletd_${version}_${arch}.deb"

work="$(mktemp -d "${TMPDIR:-/tmp}/palletd-deb.XXXXXX")"
trap 'rm -rf "$work"' EXIT
stage="$work/root"
venv="$stage$VENV_PATH"

# 1. Wheels. The source is copied first, so the build leaves no build/ or
#    *.egg-info in the checkout and ships only the packages (no tests, no data).
step "wheels for palletd $version"
mkdir -p "$work/src"
cp "$REPO/pyproject.toml" "$REPO/README.md" "$work/src/"
for pkg in appliance drivers fieldbus; do
    if [ -d "$REPO/$pkg" ]; then cp -r "$REPO/$pkg" "$work/src/"; fi
done
find "$work/src" -name __pycache__ -prune -exec rm -rf {} +
"$BUILD_PYTHON" -m pip wheel --quiet --wheel-dir "$work/wheels" "$work/src"

# 2. The venv, staged, from the wheelhouse only.
step "venv at $VENV_PATH (staged), on $TARGET_PYTHON"
"$TARGET_PYTHON" -m venv --without-pip "$venv"
"$BUILD_PYTHON" -m pip --python "$venv/bin/python" install --quiet --no-index --find-links "$work/wheels" \
    --no-compile --no-warn-script-location palletd

# 3. Relocate: cut the staging prefix out of every text file that has it.
{ grep -rlIZ --fixed-strings -e "$stage" "$venv" || true; } | xargs -0 -r sed -i "s#$stage##g"
rm -f "$venv"/bin/Activate.ps1
# Bytecode: /opt is read-only to the service (ProtectSystem=strict), so ship
# it. checked-hash pyc stay valid whatever mtimes dpkg gives the sources.
"$venv/bin/python" -m compileall -q -j0 -s "$stage" -p / --invalidation-mode checked-hash "$venv/lib" >/dev/null
leftovers="$(grep -rl --fixed-strings -e "$stage" "$stage" || true)"
[ -z "$leftovers" ] || die "staging path left in: $(echo "$leftovers" | head -5)"

# 4. Config, unit, udev rule, docs.
install -D -m 0644 "$REPO/configs/palletd.toml" "$stage/etc/palletd/palletd.toml"
install -D -m 0644 "$REPO/packaging/palletd.service" "$stage/lib/systemd/system/palletd.service"
install -D -m 0644 "$REPO/packaging/99-realsense-d415.rules" "$stage/lib/udev/rules.d/99-realsense-d415.rules"
install -D -m 0644 "$REPO/README.md" "$stage/usr/share/doc/palletd/README.md"
cat > "$stage/usr/share/doc/palletd/copyright" <<'EOF'
Format: https://www.debian.org/doc/packaging-manuals/copyright-format/1.0/
Upstream-Name: palletd

Files: *
License: proprietary
 The Python packages under /opt/palletd/venv/lib/python3.11/site-packages
 carry their own licenses in their *.dist-info directories.
EOF

# 5. Control files.
mkdir -p "$stage/DEBIAN"
installed_size="$(du -sk --exclude=DEBIAN "$stage" | cut -f1)"
sed -e "s/@VERSION@/$version/" -e "s/@ARCH@/$arch/" -e "s/@INSTALLED_SIZE@/$installed_size/" \
    "$REPO/packaging/deb/control.in" > "$stage/DEBIAN/control"
install -m 0644 "$REPO/packaging/deb/conffiles" "$stage/DEBIAN/conffiles"
for script in postinst prerm postrm; do
    install -m 0755 "$REPO/packaging/deb/$script" "$stage/DEBIAN/$script"
done

# 6. The archive: every file root-owned, whoever builds it.
step "dpkg-deb ($DEB_COMPRESSION)"
dpkg-deb --root-owner-group -Z"$DEB_COMPRESSION" --build "$stage" "$deb" >/dev/null
echo "$deb"
