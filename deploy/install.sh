#!/usr/bin/env bash
# Installs corra on a vehicle computer: the dedicated user, the four binaries, the systemd
# units and target, the tmpfiles and sysusers rules, the iceoryx2 config and the system
# config; then enables corra.target. Idempotent (run it again after a rebuild to update
# the binaries and units; an edited /etc/corra/corra.toml is never overwritten).
#
#   sudo deploy/install.sh                 # install + enable (start on next boot)
#   sudo deploy/install.sh --start         # ... and (re)start corra.target now
#   sudo deploy/install.sh --uninstall     # stop, disable, remove (keeps config, keys, user)
#   sudo deploy/install.sh --uninstall --purge   # also removes /etc/corra and the user
#
# Options:
#   --bin-dir DIR   where the built binaries are (default: <repo>/target/release;
#                   build them with `cargo build --release --workspace --bins`)
#   --prefix DIR    install prefix (default /usr/local; binaries go to PREFIX/bin)
#   --destdir DIR   stage into DIR instead of / (packaging, tests); implies --no-systemctl
#   --no-systemctl  do not call systemctl (no daemon-reload/enable/start/stop)
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
repo="$(cd "$here/.." && pwd)"

bin_dir="$repo/target/release"
prefix="/usr/local"
destdir=""
use_systemctl=1
action="install"
start_now=0
purge=0

die() { echo "install.sh: $*" >&2; exit 1; }

while [ $# -gt 0 ]; do
  case "$1" in
    --bin-dir) [ $# -ge 2 ] || die "--bin-dir needs a directory"; bin_dir="$2"; shift 2 ;;
    --prefix) [ $# -ge 2 ] || die "--prefix needs a directory"; prefix="$2"; shift 2 ;;
    --destdir) [ $# -ge 2 ] || die "--destdir needs a directory"; destdir="$2"; use_systemctl=0; shift 2 ;;
    --no-systemctl) use_systemctl=0; shift ;;
    --start) start_now=1; shift ;;
    --uninstall) action="uninstall"; shift ;;
    --purge) purge=1; shift ;;
    -h|--help) sed -n '2,20p' "${BASH_SOURCE[0]}" | sed 's/^# \{0,1\}//'; exit 0 ;;
    *) die "unknown option '$1' (expected --bin-dir, --prefix, --destdir, --no-systemctl, --start, --uninstall, --purge; see --help)" ;;
  esac
done

case "$prefix" in /*) ;; *) die "--prefix must be an absolute path, got '$prefix'" ;; esac
case "$prefix" in *[!A-Za-z0-9/_.-]*) die "--prefix may only contain letters, digits, '/', '_', '.', '-', got '$prefix'" ;; esac
if [ -n "$destdir" ]; then
  mkdir -p "$destdir"
  destdir="$(cd "$destdir" && pwd)"
elif [ "$(id -u)" -ne 0 ]; then
  die "must run as root (or stage with --destdir DIR)"
fi

# Systemd may not be PID 1 (containers, chroots): then only the files are installed.
if [ "$use_systemctl" -eq 1 ] && [ ! -d /run/systemd/system ]; then
  echo "install.sh: systemd is not running here; installing files only (no enable/start)"
  use_systemctl=0
fi

binaries=(corra-controller vicon-ingest llm-bridge corra)
services=(corra-vicon-ingest.service corra-controller.service corra-llm-bridge.service)
units=(corra.target "${services[@]}")
credentials=(openai_api_key deepseek_api_key)

root="$destdir"
unit_dir="$root/etc/systemd/system"
etc_dir="$root/etc/corra"
cred_dir="$etc_dir/credentials"
tmpfiles="$root/etc/tmpfiles.d/corra.conf"
sysusers="$root/etc/sysusers.d/corra.conf"
iox_conf="$root/etc/iceoryx2/iceoryx2.toml"
doc_dir="$root$prefix/share/doc/corra"

systemctl_() { if [ "$use_systemctl" -eq 1 ]; then systemctl "$@"; fi; }

create_user() {
  if getent_user; then return 0; fi
  if command -v systemd-sysusers >/dev/null 2>&1; then
    if [ -n "$destdir" ]; then
      systemd-sysusers --root="$destdir" "$sysusers"
    else
      systemd-sysusers "$sysusers"
    fi
  elif command -v useradd >/dev/null 2>&1; then
    useradd ${destdir:+--prefix "$destdir"} --system --user-group --no-create-home \
      --home-dir /var/lib/corra --shell /usr/sbin/nologin --comment "corra autonomous-vehicle stack" corra
  else
    die "neither systemd-sysusers nor useradd found: cannot create the user 'corra'"
  fi
  getent_user || die "the user 'corra' was not created"
}

getent_user() {
  if [ -n "$destdir" ]; then
    [ -f "$destdir/etc/passwd" ] && grep -q '^corra:' "$destdir/etc/passwd"
  else
    getent passwd corra >/dev/null 2>&1
  fi
}

# Installs a unit with the install prefix templated into its ExecStart= lines.
install_unit() {
  local src="$1" dst="$2"
  sed "s#/usr/local/bin/#$prefix/bin/#g; s#/usr/local/share/doc/#$prefix/share/doc/#g" "$src" > "$dst.tmp"
  chmod 0644 "$dst.tmp"
  mv -f "$dst.tmp" "$dst"
}

do_install() {
  for b in "${binaries[@]}"; do
    [ -x "$bin_dir/$b" ] || die "binary $bin_dir/$b not found: build with 'cargo build --release --workspace --bins' or pass --bin-dir"
  done

  mkdir -p "$root$prefix/bin" "$unit_dir" "$etc_dir" "$(dirname "$tmpfiles")" \
    "$(dirname "$sysusers")" "$(dirname "$iox_conf")" "$doc_dir"

  install -m 0644 "$here/systemd/corra-sysusers.conf" "$sysusers"
  create_user

  # Stop nothing here: `install` replaces a running binary atomically (new inode), the
  # running processes keep the old one until --start or the next restart.
  for b in "${binaries[@]}"; do
    install -m 0755 "$bin_dir/$b" "$root$prefix/bin/$b"
  done
  for u in "${units[@]}"; do
    install_unit "$here/systemd/$u" "$unit_dir/$u"
  done
  install -m 0644 "$here/systemd/corra-tmpfiles.conf" "$tmpfiles"
  [ -f "$iox_conf" ] || install -m 0644 "$here/iceoryx2/iceoryx2.toml" "$iox_conf"
  [ -f "$repo/docs/deploy.md" ] && install -m 0644 "$repo/docs/deploy.md" "$doc_dir/deploy.md"

  # The system config: readable by the corra group, never overwritten once edited.
  if [ ! -f "$etc_dir/corra.toml" ]; then
    install -m 0640 "$here/corra.toml" "$etc_dir/corra.toml"
  fi
  # Credentials: root-only; empty placeholders so that LoadCredential= finds the files
  # (the "rules" provider needs no key). Put a key in with:
  #   install -m 0600 /dev/stdin /etc/corra/credentials/openai_api_key
  mkdir -p "$cred_dir"
  chmod 0700 "$cred_dir"
  for c in "${credentials[@]}"; do
    [ -f "$cred_dir/$c" ] || install -m 0600 /dev/null "$cred_dir/$c"
  done
  if [ -z "$destdir" ]; then
    chown root:corra "$etc_dir" "$etc_dir/corra.toml"
    chmod 0750 "$etc_dir"
    chown -R root:root "$cred_dir"
    if command -v systemd-tmpfiles >/dev/null 2>&1; then
      systemd-tmpfiles --create "$tmpfiles"
    else
      install -d -m 0755 /run/corra
      install -d -m 0750 -o corra -g corra /run/corra/iceoryx2
    fi
  fi

  systemctl_ daemon-reload
  systemctl_ enable corra.target
  if [ "$start_now" -eq 1 ]; then
    systemctl_ restart corra.target "${services[@]}"
  fi
  echo "corra installed: binaries in $root$prefix/bin, units in $unit_dir, config $etc_dir/corra.toml"
  if [ "$use_systemctl" -eq 1 ]; then
    echo "corra.target is enabled; start it now with: systemctl start corra.target"
  fi
}

do_uninstall() {
  if [ "$use_systemctl" -eq 1 ]; then
    systemctl stop corra.target "${services[@]}" 2>/dev/null || true
    systemctl disable corra.target 2>/dev/null || true
  fi
  for u in "${units[@]}"; do rm -f "$unit_dir/$u"; done
  for b in "${binaries[@]}"; do rm -f "$root$prefix/bin/$b"; done
  rm -rf "$doc_dir"
  rm -f "$tmpfiles"
  # Our iceoryx2 config only if unchanged.
  if [ -f "$iox_conf" ] && cmp -s "$iox_conf" "$here/iceoryx2/iceoryx2.toml"; then
    rm -f "$iox_conf"
  fi
  [ -z "$destdir" ] && rm -rf /run/corra
  systemctl_ daemon-reload
  if [ "$purge" -eq 1 ]; then
    rm -rf "$etc_dir" "$root/var/lib/corra" "$root/var/log/corra"
    rm -f "$sysusers"
    if getent_user; then
      if [ -n "$destdir" ]; then
        for f in passwd group shadow gshadow; do
          [ -f "$destdir/etc/$f" ] && sed -i '/^corra:/d' "$destdir/etc/$f"
        done
      else
        userdel corra
      fi
    fi
    echo "corra uninstalled and purged (config, keys, state, logs and the user removed)"
  else
    echo "corra uninstalled (kept: $etc_dir, the user 'corra'; --purge removes them)"
  fi
}

case "$action" in
  install) do_install ;;
  uninstall) do_uninstall ;;
esac
