#!/bin/bash
# Boot a throwaway QEMU guest with a real SocketCAN stack (Debian 6.1 kernel, vcan) and run
# programs against it; pass/fail comes from the guest's serial output, never QEMU's exit code.
#
#   ci/vcan/run.sh [options]
#     --arch x86_64|aarch64   guest architecture (default x86_64)
#     --tests "CARGO ARGS"    build these test binaries (e.g. "-p dynamind-runtime --test vcan_socketcan")
#                             for the guest and copy them to /tests; repeatable
#     --bin FILE              copy a host file to the guest's /usr/bin; repeatable
#     --data DIR              copy a directory to the guest's /data; repeatable
#     --guest SCRIPT          shell script run in the guest after setup (default: ci/vcan/guest-tests.sh,
#                             which runs every /tests/* binary); it must print "VCAN-RESULT PASS ..."
#     --modules "M1 M2"       extra kernel modules to load, with their dependencies (e.g. vivid)
#     --smp N                 guest CPUs (default 1; 2 gives two processes their own vCPU)
#     --timeout SECONDS       whole boot+run limit (default 900)
#     --work DIR              cache of downloaded/extracted packages (default target/vcan-qemu/ARCH)
#
# Files the guest script writes to /out come back to WORK/out/ (checksummed over the serial line).
#
# Everything the guest needs (qemu-system-*, kernel + modules, busybox, can-utils, iproute2's tc
# and the guest libc) is downloaded with `apt-get download` and unpacked with `dpkg-deb -x` into the
# work dir; nothing is installed on the host (installing qemu-system-x86 with apt would remove the
# host's newer qemu-utils). Host prerequisites: apt lists for the host (apt-get update), cpio, jq,
# binutils (readelf, strings), and for aarch64 gcc-aarch64-linux-gnu + libc6-dev-arm64-cross.
set -euo pipefail
ROOT=$(cd "$(dirname "$0")/../.." && pwd)
ARCH=x86_64
TESTS=()
BINS=()
DATAS=()
GUEST=$ROOT/ci/vcan/guest-tests.sh
TIMEOUT=900
MODULES=
SMP=1
W=
while [ $# -gt 0 ]; do
  case $1 in
    --arch) ARCH=$2; shift 2 ;;
    --tests) TESTS+=("$2"); shift 2 ;;
    # Absolute now: the harness works in the cache directory later.
    --bin) BINS+=("$(realpath -m "$2")"); shift 2 ;;
    --data) DATAS+=("$(realpath -m "$2")"); shift 2 ;;
    --guest) GUEST=$(realpath -m "$2"); shift 2 ;;
    --timeout) TIMEOUT=$2; shift 2 ;;
    --modules) MODULES=$2; shift 2 ;;
    --smp) SMP=$2; shift 2 ;;
    --work) W=$2; shift 2 ;;
    -h|--help) sed -n '2,20p' "$0"; exit 0 ;;
    *) echo "vcan: unknown option '$1' (see --help)" >&2; exit 2 ;;
  esac
done
# Absolute: the harness cds into it and names files under it afterwards.
W=$(realpath -m "${W:-$ROOT/target/vcan-qemu/$ARCH}")
T0=$(date +%s.%N)
since() { awk -v a="$(date +%s.%N)" -v b="$1" 'BEGIN{printf "%.1f", a-b}'; }
say() { echo "[vcan $ARCH $(since "$T0")s] $*"; }
die() { echo "vcan: $*" >&2; exit 1; }

case $ARCH in
  x86_64)
    DARCH=amd64; QPKG=qemu-system-x86; QBIN=qemu-system-x86_64; CON=ttyS0; QARGS=(-M pc)
    # Host test binaries run as they are: the guest gets the host's shared libraries beside them.
    RT= ; LIBDIR=lib/x86_64-linux-gnu ;;
  aarch64)
    DARCH=arm64; QPKG=qemu-system-arm; QBIN=qemu-system-aarch64; CON=ttyAMA0
    QARGS=(-M virt -cpu cortex-a72)
    # Static binaries (+crt-static in .cargo/config.toml): nothing to resolve in the guest.
    RT=aarch64-unknown-linux-gnu; LIBDIR=lib/aarch64-linux-gnu ;;
  *) die "--arch must be x86_64 or aarch64, not '$ARCH'" ;;
esac
for tool in cpio jq readelf strings apt-get dpkg-deb gzip; do
  command -v $tool >/dev/null || die "host tool '$tool' missing (apt-get install cpio jq binutils)"
done
[ -f "$GUEST" ] || die "guest script $GUEST not found"
mkdir -p "$W"
cd "$W"

# ---- 1. QEMU, extracted (cached) ----
if [ ! -x qemu/usr/bin/$QBIN ]; then
  say "fetching $QPKG (extracted, not installed)"
  rm -rf debs-qemu qemu; mkdir -p debs-qemu qemu
  # The packages apt would have to add for qemu; those already on the host are not needed.
  QDEPS=$(apt-get install -s --no-install-recommends "$QPKG" | awk '/^Inst /{print $2}')
  [ -n "$QDEPS" ] || die "apt-get install -s $QPKG listed nothing: run apt-get update"
  (cd debs-qemu && apt-get -o APT::Sandbox::User=root download -qq $QDEPS)
  for d in debs-qemu/*.deb; do dpkg-deb -x "$d" qemu; done
fi
QEMU=$W/qemu/usr/bin/$QBIN
export LD_LIBRARY_PATH="$W/qemu/usr/lib/x86_64-linux-gnu:$W/qemu/lib/x86_64-linux-gnu${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
"$QEMU" --version | head -1

# ---- 2. guest packages through a private apt state (no dpkg --add-architecture) ----
GUEST_PKGS="busybox-static can-utils libc6 iproute2 libmnl0 libelf1 zlib1g libbpf1 libcap2 libbsd0 libmd0 libxtables12 libdb5.3 libselinux1 libpcre2-8-0 libtirpc3 libgssapi-krb5-2 libkrb5-3 libk5crypto3 libcom-err2 libkrb5support0 libkeyutils1 libzstd1"
A=$W/apt
AO=(-o APT::Architecture=$DARCH -o APT::Architectures=$DARCH -o Dir::State::Lists=$A/lists
    -o Dir::Cache=$A/cache -o Dir::State::status=$A/status -o APT::Sandbox::User=root)
if [ ! -f groot/.done ]; then
  say "fetching guest kernel, busybox, can-utils, iproute2, libc for $DARCH"
  mkdir -p "$A/lists/partial" "$A/cache/archives/partial" debs-guest; : > "$A/status"
  apt-get "${AO[@]}" update -qq
  KPKG=$(apt-cache "${AO[@]}" depends linux-image-$DARCH | awk '/Depends: linux-image-/{print $2; exit}')
  [ -n "$KPKG" ] || die "no linux-image package found for $DARCH"
  (cd debs-guest && rm -f ./*.deb && apt-get "${AO[@]}" download -qq "$KPKG" $GUEST_PKGS)
  rm -rf groot && mkdir -p groot
  for d in debs-guest/*.deb; do dpkg-deb -x "$d" groot; done
  ls debs-guest > packages-used.txt
  touch groot/.done
fi
KVER=$(ls groot/lib/modules)
KMOD=groot/lib/modules/$KVER

# ---- 3. test binaries ----
TESTBINS=()
for t in "${TESTS[@]}"; do
  say "cargo test --no-run ${RT:+--target $RT} $t"
  # shellcheck disable=SC2086  # $t is a list of cargo arguments
  mapfile -t got < <(cd "$ROOT" && nice -n 10 cargo test --no-run ${RT:+--target $RT} $t \
      --message-format=json-render-diagnostics | jq -r 'select(.profile.test == true) | .executable // empty')
  [ ${#got[@]} -gt 0 ] || die "no test binaries built for '$t'"
  TESTBINS+=("${got[@]}")
done

# ---- 4. initramfs ----
say "building initramfs (kernel $KVER)"
I=$W/initramfs
rm -rf "$I"; mkdir -p "$I"/{bin,sbin,usr/bin,usr/sbin,proc,sys,dev,tmp,tests,data,lib/modules,$LIBDIR}
cp groot/bin/busybox "$I/bin/"
cp groot/usr/bin/candump groot/usr/bin/cansend groot/usr/bin/cangen "$I/usr/bin/"
cp groot/sbin/tc "$I/usr/sbin/" 2>/dev/null || cp groot/usr/sbin/tc "$I/usr/sbin/"
# Shared libraries of the guest-arch helper programs, resolved from the extracted packages.
find_lib() { find groot/lib groot/usr/lib -name "$1" \( -type f -o -type l \) 2>/dev/null | head -1; }
declare -A HAVE=()
add_libs() {  # add_libs ELF: copy its NEEDED libraries (recursively) from groot into the guest
  local n p
  for n in $(readelf -d "$1" 2>/dev/null | sed -n 's/.*(NEEDED).*\[\(.*\)\]/\1/p'); do
    [ -n "${HAVE[$n]:-}" ] && continue
    p=$(find_lib "$n"); [ -n "$p" ] || die "guest library $n (needed by $1) not in the extracted packages"
    HAVE[$n]=1; cp -L "$p" "$I/$LIBDIR/$n"; add_libs "$p"
  done
}
for b in "$I"/usr/bin/* "$I"/usr/sbin/*; do add_libs "$b"; done
# The dynamic loader, at the path the binaries ask for (/lib64/ld-linux-x86-64.so.2, /lib/ld-linux-aarch64.so.1).
interp=$(readelf -l "$I/usr/bin/candump" | sed -n 's/.*interpreter: \(.*\)\]/\1/p')
mkdir -p "$I$(dirname "$interp")"; cp -L "$(find_lib "$(basename "$interp")")" "$I$interp"
copy_host_prog() {  # copy_host_prog FILE DESTDIR: a program built on the host, with its libraries if dynamic
  cp "$1" "$I/$2/"
  if [ "$ARCH" = x86_64 ] && readelf -l "$1" | grep -q interpreter; then
    # Same distribution as the guest userland: the host's libraries fit the host-built binary.
    ldd "$1" | awk '/=> \//{print $3}' | while read -r l; do cp -L "$l" "$I/$LIBDIR/"; done
  fi
}
for t in "${TESTBINS[@]}"; do copy_host_prog "$t" tests; done
for b in "${BINS[@]}"; do [ -f "$b" ] || die "--bin $b: no such file"; copy_host_prog "$b" usr/bin; done
for d in "${DATAS[@]}"; do [ -d "$d" ] || die "--data $d: no such directory"; cp -r "$d" "$I/data/"; done
modpath() { find "$KMOD" \( -name "$1.ko*" -o -name "${1//-/_}.ko*" -o -name "${1//_/-}.ko*" \) | head -1; }
moddeps() {  # module file paths, dependencies first, from each .ko's depends= field
  local p d; p=$(modpath "$1"); [ -n "$p" ] || die "kernel module $1 not in $KVER"
  for d in $(strings -a "$p" | sed -n 's/^depends=//p' | tr , ' '); do moddeps "$d"; done; echo "$p"
}
: > "$I/modules.list"
for p in $( (moddeps can-raw; moddeps vcan; moddeps sch_tbf; for m in $MODULES; do moddeps "$m"; done) | awk '!s[$0]++'); do
  case $p in *.xz) xz -dc "$p" > "$I/lib/modules/$(basename "${p%.xz}")"; p=${p%.xz} ;;
             *) cp "$p" "$I/lib/modules/" ;; esac
  basename "$p" >> "$I/modules.list"
done
cp "$ROOT/ci/vcan/init.sh" "$I/init"; chmod +x "$I/init"
cp "$GUEST" "$I/guest.sh"; chmod +x "$I/guest.sh"
(cd "$I" && find . | cpio -o -H newc --quiet | gzip -1) > initrd.gz
say "initramfs $(du -h initrd.gz | cut -f1), ${#TESTBINS[@]} test binaries, ${#BINS[@]} programs"

# ---- 5. boot ----
# /dev/kvm on this kind of machine is a nested backend that hangs stock kernels: always TCG.
QL=()
for d in "$W/qemu/usr/share/qemu" "$W/qemu/usr/share/seabios" "$W/qemu/usr/lib/ipxe/qemu"; do
  [ -d "$d" ] && QL+=(-L "$d")
done
say "booting $QBIN -accel tcg"
B0=$(date +%s.%N)
set +e
timeout "$TIMEOUT" "$QEMU" "${QARGS[@]}" "${QL[@]}" -accel tcg -smp "$SMP" -m 1024 -nic none -nographic \
  -no-reboot -kernel "groot/boot/vmlinuz-$KVER" -initrd initrd.gz \
  -append "console=$CON quiet panic=-1" </dev/null | tee serial.log |
  awk '/^VCAN-FILE-BEGIN/ { print; skip = 1; next } /^VCAN-FILE-END/ { skip = 0 } !skip'
qrc=${PIPESTATUS[0]}
set -e
say "qemu exited rc=$qrc after $(since "$B0") s (boot + run); serial log: $W/serial.log"

# ---- 6. files from the guest's /out ----
rm -rf out; mkdir -p out
awk -v dir=out '
  { sub(/\r$/, "") }
  /^VCAN-FILE-BEGIN / { name = $2; sum = $3; file = dir "/" name ".b64"; printf "" > file; inside = 1; next }
  /^VCAN-FILE-END/ { close(file); print name, sum > (dir "/SHA256SUMS.expected"); inside = 0; next }
  inside { print >> file }
' serial.log
if [ -f out/SHA256SUMS.expected ]; then
  while read -r name sum; do
    base64 -d "out/$name.b64" > "out/$name" && rm "out/$name.b64"
    [ "$(sha256sum "out/$name" | cut -d' ' -f1)" = "$sum" ] || die "FAIL: guest file $name corrupted on the serial line"
  done < out/SHA256SUMS.expected
  say "guest files: $(cd out && ls | grep -v SHA256SUMS | tr '\n' ' ')(in $W/out)"
fi

# ---- 7. verdict, from the guest's own words ----
R=$(grep -a 'VCAN-RESULT' serial.log | tr -d '\r' | tail -1 || true)
[ -n "$R" ] || die "FAIL: the guest printed no VCAN-RESULT line (qemu rc=$qrc, timeout ${TIMEOUT}s?)"
case $R in
  "VCAN-RESULT PASS"*) say "PASS: $R (total $(since "$T0") s)" ;;
  *) die "FAIL: $R" ;;
esac
