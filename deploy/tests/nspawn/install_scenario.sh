#!/bin/bash
# Runs inside a throwaway systemd (see deploy/tests/nspawn.rs): the real install.sh with
# the real binaries (prefix /opt/corra: the host's /usr is read-only here), twice, then
# uninstall --purge. Writes facts to /out; the Rust test judges them.
set -u
out=/out
fact() { echo "$1=$2" >> "$out/facts.txt"; }
wait_for() { local n=$(( $1 * 10 )); shift; for _ in $(seq 1 "$n"); do "$@" && return 0; sleep 0.1; done; return 1; }
active() { [ "$(systemctl is-active "$1")" = active ]; }
services="corra-vicon-ingest.service corra-controller.service corra-llm-bridge.service"
: > "$out/facts.txt"
# The shipped vehicle config binds the vehicle computer's address on the Vicon network
# (192.168.10.2): the container's private network gets that address, as the vehicle has.
ip link set lo up 2>/dev/null
ip addr add 192.168.10.2/32 dev lo 2>/dev/null
fact vicon_addr "$(ip -o addr show dev lo | grep -c '192.168.10.2/')"

/src/deploy/install.sh --bin-dir /opt/bins --prefix /opt/corra --start > "$out/install1.log" 2>&1
fact install1_rc $?
for s in $services; do wait_for 20 active "$s"; fact "active1_$s" "$(systemctl is-active "$s")"; done
fact enabled "$(systemctl is-enabled corra.target)"
fact user "$(getent passwd corra | cut -d: -f1,7)"
fact run_dir "$(stat -c '%U:%G %a' /run/corra/iceoryx2)"
fact config "$(stat -c '%U:%G %a' /etc/corra/corra.toml)"
fact credentials "$(stat -c '%U:%G %a' /etc/corra/credentials)"
fact exec_start "$(systemctl show -p ExecStart --value corra-controller.service | grep -o 'path=[^ ;]*')"
ctl_pid=$(systemctl show -p MainPID --value corra-controller.service)
sleep 2
fact ctl_user "$(ps -o user= -p "$ctl_pid")"

# Again, without --start: nothing changes, nothing restarts.
/src/deploy/install.sh --bin-dir /opt/bins --prefix /opt/corra > "$out/install2.log" 2>&1
fact install2_rc $?
fact ctl_pid_same "$([ "$(systemctl show -p MainPID --value corra-controller.service)" = "$ctl_pid" ] && echo yes || echo no)"

/src/deploy/install.sh --prefix /opt/corra --uninstall --purge > "$out/uninstall.log" 2>&1
fact uninstall_rc $?
for s in $services; do fact "after_$s" "$(systemctl is-active "$s")"; done
fact units_left "$(ls /etc/systemd/system | grep -c '^corra' || true)"
fact user_left "$(getent passwd corra | wc -l)"
fact etc_left "$([ -e /etc/corra ] && echo yes || echo no)"
fact bins_left "$(ls /opt/corra/bin 2>/dev/null | wc -l)"
fact done 1
journalctl --no-pager -o short-monotonic > "$out/journal.txt" 2>&1
