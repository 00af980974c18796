#!/usr/bin/env bash
# Installs prop3d: the binary, ONNX Runtime with its licence, the models, the pipeline files, the KITTI
# sample with its licence, and the systemd units; writes a manifest that `--uninstall` reads.
#
#   deploy/install.sh [--prefix P] [--destdir D] [--no-build] [--bin FILE] [--no-sample] [--user U]
#                     [--config FILE]
#   deploy/install.sh --uninstall [--prefix P] [--destdir D]
#
#   --prefix P     where it goes (default /usr/local): P/bin/prop3d, P/lib/prop3d/ (ONNX Runtime),
#                  P/share/prop3d/{models,config,sample}, P/share/doc/prop3d/ (licences), the config in
#                  P/etc/prop3d/ (/etc/prop3d when P is /usr), the units in P/lib/systemd/system/.
#   --destdir D    stage the tree under D (for a package): nothing outside D is touched, and the steps
#                  that would (useradd, systemctl) are printed instead of run.
#   --no-build     use target/release/prop3d and target/onnxruntime/ as they are (no cargo, no network).
#   --bin FILE     install this prop3d executable (implies --no-build for the binary).
#   --no-sample    leave out the KITTI sample (CC BY-NC-SA 3.0, non-commercial): the installed
#                  pipeline.toml then needs a [source] dataset of your own.
#   --user U       the system user and group the units run as (default prop3d).
#   --config FILE  the pipeline installed as pipeline.toml (default deploy/config/default.toml).
#   --uninstall    remove exactly the files the manifest of P (under D) lists; a config file changed
#                  since it was installed is kept (and named).
#
# cargo never runs as root: as root, the build runs as $SUDO_USER, or else build first as your user and
# install with --no-build.
set -euo pipefail
cd "$(dirname "$0")/.."
repo=$PWD

prefix=/usr/local
destdir=
build=1
bin=
sample=1
user=prop3d
config=deploy/config/default.toml
uninstall=0
die() { echo "install.sh: $*" >&2; exit 1; }
while [[ $# -gt 0 ]]; do
  case "$1" in
    --prefix) prefix=${2:?--prefix needs a folder}; shift 2 ;;
    --prefix=*) prefix=${1#*=}; shift ;;
    --destdir) destdir=${2:?--destdir needs a folder}; shift 2 ;;
    --destdir=*) destdir=${1#*=}; shift ;;
    --no-build) build=0; shift ;;
    --bin) bin=${2:?--bin needs a file}; shift 2 ;;
    --bin=*) bin=${1#*=}; shift ;;
    --no-sample) sample=0; shift ;;
    --user) user=${2:?--user needs a name}; shift 2 ;;
    --user=*) user=${1#*=}; shift ;;
    --config) config=${2:?--config needs a file}; shift 2 ;;
    --config=*) config=${1#*=}; shift ;;
    --uninstall) uninstall=1; shift ;;
    -h|--help) sed -n '2,26p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
    -*) die "unknown option $1 (--help lists them)" ;;
    *) config=$1; shift ;; # the old form: install.sh CONFIG
  esac
done
[[ $prefix == /* ]] || die "--prefix must be absolute (got $prefix)"
[[ $user =~ ^[a-z_][a-z0-9_-]*$ ]] || die "--user: $user is not a user name"
prefix=${prefix%/}
[[ -n $prefix ]] || prefix=/
if [[ -n $destdir ]]; then
  mkdir -p "$destdir"
  destdir=$(cd "$destdir" && pwd)
  [[ $destdir != / ]] || destdir=
fi

bindir=$prefix/bin
libdir=$prefix/lib/prop3d
sharedir=$prefix/share/prop3d
docdir=$prefix/share/doc/prop3d
unitdir=$prefix/lib/systemd/system
if [[ $prefix == /usr ]]; then etcdir=/etc/prop3d; else etcdir=$prefix/etc/prop3d; fi
manifest=$sharedir/install-manifest
ort_lib=libonnxruntime.so.1.31.1

# ---------------------------------------------------------------------------------------- uninstall
if [[ $uninstall == 1 ]]; then
  m=$destdir$manifest
  [[ -f $m ]] || die "no manifest at $m: nothing of prop3d is installed with prefix $prefix${destdir:+ under $destdir}"
  kept=0
  # Files first (f SHA256 PATH), then the folders this install created (d - PATH), deepest first.
  while read -r kind sum path; do
    [[ $kind == f ]] || continue
    t=$destdir$path
    if [[ -L $t || ! -e $t ]]; then continue; fi
    if [[ $(sha256sum "$t" | cut -d' ' -f1) != "$sum" ]]; then
      echo "kept (changed since it was installed): $path"
      kept=1
      continue
    fi
    rm -f "$t"
  done < "$m"
  dirs=$(awk '$1 == "d" { sub(/^d - /, ""); print }' "$m" | sort -r)
  rm -f "$m"
  while IFS= read -r path; do
    if [[ -n $path ]]; then rmdir "$destdir$path" 2>/dev/null || echo "kept (not empty): $path"; fi
  done <<< "$dirs"
  echo "uninstalled prop3d from $prefix${destdir:+ (under $destdir)}"
  if [[ -z $destdir ]]; then
    echo "left for you: the user and group $user (userdel $user), /run/prop3d (gone at reboot)"
  fi
  [[ $kept == 0 ]] || echo "the files named 'kept' are yours now: remove them by hand if you do not need them"
  exit 0
fi

# ---------------------------------------------------------------------------------------- build
if [[ -z $bin ]]; then bin=target/release/prop3d; fi
as_user() {
  # cargo and pip never run as root: they would leave root-owned files in the tree and run build
  # scripts of every crate with full privileges.
  if [[ $EUID -ne 0 ]]; then "$@"; return; fi
  if [[ -n ${SUDO_USER:-} && ${SUDO_USER} != root ]]; then
    runuser -u "$SUDO_USER" -- "$@"
    return
  fi
  die "not building as root: build as your user (scripts/setup-ort; cargo build --release --locked -p prop3d-supervisor), then run install.sh --no-build as root"
}
if [[ $build == 1 && $bin == target/release/prop3d ]]; then
  as_user scripts/setup-ort
  as_user cargo build --release --locked -p prop3d-supervisor
fi
[[ -x $bin ]] || die "$bin: no prop3d executable (build it: cargo build --release --locked -p prop3d-supervisor)"
for f in "$ort_lib" libonnxruntime_providers_shared.so LICENSE ThirdPartyNotices.txt; do
  [[ -f target/onnxruntime/$f ]] || die "target/onnxruntime/$f is missing: run scripts/setup-ort (it takes ONNX Runtime and its licence from PyPI)"
done
[[ -f $config ]] || die "$config: no such pipeline file"
if [[ -f $destdir$manifest ]]; then
  die "prop3d is installed with prefix $prefix${destdir:+ under $destdir} already: run install.sh --uninstall first (it removes what $manifest lists)"
fi

# ---------------------------------------------------------------------------------------- install
# The manifest's lines, kept in memory (no temporary file outside the destination).
entries=
# Creates the folders above a target that do not exist yet, and records them.
mkdirs() {
  local d=$1 missing=()
  while [[ ! -d $destdir$d ]]; do missing+=("$d"); d=$(dirname "$d"); done
  local i
  for ((i=${#missing[@]}-1; i>=0; i--)); do
    mkdir -m 0755 "$destdir${missing[i]}"
    entries+="d - ${missing[i]}"$'\n'
  done
}
# put MODE SRC TARGET: installs one file and records it with its hash.
put() {
  local mode=$1 src=$2 dst=$3
  mkdirs "$(dirname "$dst")"
  install -m "$mode" "$src" "$destdir$dst"
  entries+="f $(sha256sum "$destdir$dst" | cut -d' ' -f1) $dst"$'\n'
}
# put_stdin MODE TARGET: installs what comes on stdin.
put_stdin() {
  local mode=$1 dst=$2
  mkdirs "$(dirname "$dst")"
  rm -f "$destdir$dst"
  (umask 077 && cat > "$destdir$dst")
  chmod "$mode" "$destdir$dst"
  entries+="f $(sha256sum "$destdir$dst" | cut -d' ' -f1) $dst"$'\n'
}
# tree SRC TARGET: a folder's files, keeping its layout.
put_tree() {
  local src=$1 dst=$2 f
  while IFS= read -r -d '' f; do
    put 0644 "$src/$f" "$dst/$f"
  done < <(cd "$src" && find . -type f -printf '%P\0' | sort -z)
}

put 0755 "$bin" "$bindir/prop3d"
put 0644 "target/onnxruntime/$ort_lib" "$libdir/$ort_lib"
put 0644 target/onnxruntime/libonnxruntime_providers_shared.so "$libdir/libonnxruntime_providers_shared.so"
put 0644 target/onnxruntime/LICENSE "$docdir/onnxruntime/LICENSE"
put 0644 target/onnxruntime/ThirdPartyNotices.txt "$docdir/onnxruntime/ThirdPartyNotices.txt"
put 0644 LICENSE "$docdir/LICENSE"
put 0644 THIRD_PARTY_NOTICES "$docdir/THIRD_PARTY_NOTICES"
# The pictures' font is compiled into prop3d; its licence goes with it.
put 0644 shared/viz/fonts/LICENSE-DejaVu.txt "$docdir/dejavu/LICENSE"
put_tree deploy/models "$sharedir/models"
for f in deploy/config/*.toml; do put 0644 "$f" "$sharedir/config/$(basename "$f")"; done
if [[ $sample == 1 ]]; then
  # README.md and LICENSE carry the KITTI attribution and its CC BY-NC-SA 3.0 licence.
  put_tree deploy/sample/kitti "$sharedir/sample/kitti"
fi

# The operator's pipeline file. Its paths into the shipped data are written relative to the data folder
# (`models/...`, `sample/...`): prop3d resolves a relative path against the config file's folder, then
# against <bin>/../share/prop3d, so the installed tree works wherever it is (also staged under D).
rewrite_config() { sed -e 's|"\.\./models/|"models/|g' -e 's|"\.\./sample/|"sample/|g' "$config"; }
if [[ $sample == 0 ]] && rewrite_config | grep -q '"sample/'; then
  echo "note: $etcdir/pipeline.toml replays the KITTI sample, which --no-sample left out: set [source] dataset" >&2
fi
mkdirs "$etcdir"
chmod 0750 "$destdir$etcdir"
if [[ -f $destdir$etcdir/pipeline.toml ]] && ! cmp -s <(rewrite_config) "$destdir$etcdir/pipeline.toml"; then
  # An operator's file stays; the shipped one goes beside it.
  put_stdin 0640 "$etcdir/pipeline.toml.new" < <(rewrite_config)
  echo "kept your $etcdir/pipeline.toml; the shipped one is $etcdir/pipeline.toml.new"
else
  put_stdin 0640 "$etcdir/pipeline.toml" < <(rewrite_config)
fi

# Units: the paths and the user of this install.
# (put_stdin reads a process substitution, not a pipe: a pipe would run it in a subshell, and its
# manifest line would be lost.)
unit_text() {
  sed -e "s|/usr/local/bin/prop3d|$bindir/prop3d|g" \
      -e "s|/usr/local/lib/prop3d|$libdir|g" \
      -e "s|/etc/prop3d|$etcdir|g" \
      -e "s|^User=prop3d$|User=$user|" -e "s|^Group=prop3d$|Group=$user|" \
      -e "s|^Environment=PROP3D_GROUP=prop3d$|Environment=PROP3D_GROUP=$user|" "$1"
}
for f in deploy/systemd/*.service deploy/systemd/*.target; do
  put_stdin 0644 "$unitdir/$(basename "$f")" < <(unit_text "$f")
done

# The manifest: every file with its hash, then every folder this install created.
mkdirs "$sharedir"
{ grep '^f ' <<< "$entries" | sort -k3; grep '^d ' <<< "$entries" || true; } > "$destdir$manifest"
echo "installed prop3d into $prefix${destdir:+ (staged under $destdir)}: $(grep -c '^f ' "$destdir$manifest") files, listed in $manifest"

# ---------------------------------------------------------------------------------------- system steps
steps=(
  "getent group $user >/dev/null || groupadd --system $user"
  "getent passwd $user >/dev/null || useradd --system --gid $user --no-create-home --home-dir / --shell /usr/sbin/nologin $user"
  "chown root:$user $etcdir $etcdir/pipeline.toml"
)
if [[ $unitdir != /usr/lib/systemd/system && $unitdir != /usr/local/lib/systemd/system ]]; then
  steps+=("systemctl link $unitdir/*.service $unitdir/*.target")
fi
steps+=("systemctl daemon-reload" "systemctl enable --now prop3d.service   # or: prop3d-stages.target")
if [[ -n $destdir ]]; then
  echo "staged only: the packager (or you, as root, once the tree is in place) runs:"
  printf '  %s\n' "${steps[@]}"
  exit 0
fi
if [[ $EUID -ne 0 ]]; then
  echo "not root: the system steps are yours (as root):"
  printf '  %s\n' "${steps[@]}"
  exit 0
fi
getent group "$user" >/dev/null || groupadd --system "$user"
getent passwd "$user" >/dev/null || useradd --system --gid "$user" --no-create-home --home-dir / \
  --shell /usr/sbin/nologin "$user"
chown "root:$user" "$etcdir" "$etcdir/pipeline.toml"
if [[ -d /run/systemd/system ]]; then
  if [[ $unitdir != /usr/lib/systemd/system && $unitdir != /usr/local/lib/systemd/system ]]; then
    systemctl link "$unitdir"/*.service "$unitdir"/*.target
  fi
  systemctl daemon-reload
  echo "next: systemctl enable --now prop3d.service (prop3d supervises the stages), or"
  echo "      systemctl enable --now prop3d-stages.target (systemd supervises them)"
else
  echo "systemd is not running here: the units are installed in $unitdir, not loaded"
fi
