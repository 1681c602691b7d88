#!/bin/bash
# Runs inside a throwaway systemd (systemd-nspawn, see deploy/tests/nspawn.rs) with the
# corra units and the real binaries on the simulator. Writes facts to /out; the Rust test
# judges them. Steps: start corra.target; SIGKILL the bridge; SIGSTOP the controller (the
# watchdog must restart it); stop corra.target.
set -u
out=/out
cfg=/etc/corra/corra.toml
now() { date +%s.%N; }
prop() { systemctl show -p "$2" --value "$1"; }
fact() { echo "$1=$2" >> "$out/facts.txt"; }
# corra top as the service user (root-owned iceoryx2 files would lock the services out).
# (setpriv, not runuser/su: those go through PAM, which the throwaway system lacks).
snap() {
  local rc=0
  setpriv --reuid="$(id -u corra)" --regid="$(id -g corra)" --clear-groups -- \
    /opt/corra/bin/corra top --config "$cfg" --once --json --listen-ms 500 \
    > "$out/snap_$1.json" 2>> "$out/top.err" || rc=$?
  echo "$1 $(now) rc=$rc" >> "$out/snaps.txt"
}
wait_for() { # wait_for SECONDS COMMAND...: polls every 0.1 s
  local n=$(( $1 * 10 )); shift
  for _ in $(seq 1 "$n"); do "$@" && return 0; sleep 0.1; done
  return 1
}
active() { [ "$(systemctl is-active "$1")" = active ]; }
services="corra-vicon-ingest.service corra-controller.service corra-llm-bridge.service"

: > "$out/facts.txt"
fact boot_state "$(systemctl is-system-running)"
systemctl start corra.target
for s in $services; do
  wait_for 20 active "$s"; fact "started_$s" "$(systemctl is-active "$s")"
done
sleep 3
snap start

# 1. SIGKILL of the bridge restarts only the bridge.
ctl_pid=$(prop corra-controller.service MainPID)
ing_pid=$(prop corra-vicon-ingest.service MainPID)
br_pid=$(prop corra-llm-bridge.service MainPID)
fact ctl_pid_before "$ctl_pid"; fact ingest_pid_before "$ing_pid"; fact bridge_pid_before "$br_pid"
kill -KILL "$br_pid"
fact bridge_killed_at "$(now)"
for i in 1 2 3 4 5 6 7 8; do snap "kill_$i"; done
newbr() { p=$(prop corra-llm-bridge.service MainPID); [ "$p" != 0 ] && [ "$p" != "$br_pid" ] && active corra-llm-bridge.service; }
wait_for 10 newbr
fact bridge_pid_after "$(prop corra-llm-bridge.service MainPID)"
fact bridge_nrestarts "$(prop corra-llm-bridge.service NRestarts)"
fact ctl_pid_after_bridge_kill "$(prop corra-controller.service MainPID)"
fact ctl_nrestarts_after_bridge_kill "$(prop corra-controller.service NRestarts)"
fact ingest_pid_after_bridge_kill "$(prop corra-vicon-ingest.service MainPID)"

# 2. A hung controller (SIGSTOP) is restarted by the watchdog.
kill -STOP "$ctl_pid"
fact ctl_stopped_at "$(now)"
newctl() { p=$(prop corra-controller.service MainPID); [ "$p" != 0 ] && [ "$p" != "$ctl_pid" ] && active corra-controller.service; }
if wait_for 20 newctl; then fact ctl_restarted_at "$(now)"; fi
fact ctl_pid_after_hang "$(prop corra-controller.service MainPID)"
fact ctl_nrestarts_after_hang "$(prop corra-controller.service NRestarts)"
fact ctl_result_log "$(journalctl -u corra-controller.service --no-pager -o cat | grep -c -i 'watchdog timeout')"
sleep 2
snap after_hang

# 3. Stopping the target stops all three.
systemctl stop corra.target
stopped() { case "$(systemctl is-active "$1")" in inactive|failed) return 0 ;; *) return 1 ;; esac; }
for s in $services; do
  wait_for 10 stopped "$s"
  fact "stopped_$s" "$(systemctl is-active "$s")"
done
fact done 1
journalctl --no-pager -o short-monotonic > "$out/journal.txt" 2>&1
