#!/bin/busybox sh
# /init of the vcan test guest: real SocketCAN (can, can-raw, can-dev, vcan), then /guest.sh.
# The harness decides pass/fail from the VCAN-RESULT line printed here, never QEMU's exit code.
# Applets go to /bin only, after the real can-utils and iproute2 in PATH (busybox has its own tc).
/bin/busybox --install -s /bin
export PATH=/usr/sbin:/usr/bin:/bin
export LD_LIBRARY_PATH=/lib/x86_64-linux-gnu:/lib/aarch64-linux-gnu
mount -t proc proc /proc; mount -t sysfs sysfs /sys; mount -t devtmpfs devtmpfs /dev
mount -t tmpfs tmpfs /tmp
for m in $(cat /modules.list); do insmod /lib/modules/$m || echo "VCAN-INSMOD-FAIL $m"; done
ip link set lo up
# vcan0: CAN FD capable (vcan's default MTU 72); vcan1: classic only (MTU 16).
ip link add dev vcan0 type vcan && ip link set vcan0 up
ip link add dev vcan1 type vcan && ip link set vcan1 mtu 16 && ip link set vcan1 up
# busybox sh runs its own applets before PATH (standalone shell): call iproute2 tc by path.
export TC=/usr/sbin/tc
export VCAN_IFACE=vcan0 VCAN_CLASSIC_IFACE=vcan1 RUST_BACKTRACE=1
echo "VCAN-GUEST kernel=$(uname -r) arch=$(uname -m) links: $(ip -o link show | awk -F': ' '{printf "%s ", $2}')"
mkdir -p /out
cd /tmp
sh /guest.sh
rc=$?
# Files the guest script left in /out go back to the host over the serial line (no shared disk):
# base64 between markers, decoded by the harness into WORK/out/ (CI keeps them as artifacts).
for f in /out/*; do
  [ -f "$f" ] || continue
  echo "VCAN-FILE-BEGIN $(basename "$f") $(sha256sum "$f" | cut -d' ' -f1)"
  base64 "$f"
  echo "VCAN-FILE-END"
done
if [ $rc -eq 0 ]; then v=PASS; else v=FAIL; fi
echo "VCAN-RESULT $v rc=$rc uptime_s=$(cut -d' ' -f1 /proc/uptime)"
poweroff -f
