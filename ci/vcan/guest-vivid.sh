#!/bin/sh
# Guest script for the camera (run.sh --modules vivid --guest ci/vcan/guest-vivid.sh): the V4L2
# tests in /tests against the kernel's vivid camera, with their measurements printed
# (--nocapture); then, when the harness brought `dynamind` (--bin), a bundle and an arm config
# (--data runtime/bundles --data firmware-config/examples), `dynamind run --camera` feeds the real
# control loop from vivid on vcan0, with `dynamind-sim firmware` (--bin) as the arm.
rc=0
n=0
cap=
for d in /sys/class/video4linux/video*; do
  [ "$(cat "$d/name" 2>/dev/null)" = vivid-000-vid-cap ] && cap=/dev/$(basename "$d") && break
done
[ -n "$cap" ] || { echo "guest-vivid: no vivid capture node (insmod vivid failed?)"; exit 1; }
echo "guest-vivid: vivid capture node $cap"
for t in /tests/*; do
  [ -x "$t" ] || continue
  n=$((n + 1))
  echo "=== $t"
  "$t" --test-threads=1 --nocapture || rc=1
done
[ $n -gt 0 ] || { echo "guest-vivid: no test binaries in /tests"; exit 1; }

bundle=$(ls -d /data/*/demo-int8 /data/demo-int8 2>/dev/null | head -1)
arm=$(ls /data/*/arm.toml /data/arm.toml 2>/dev/null | head -1)
if command -v dynamind >/dev/null && [ -n "$bundle" ] && [ -n "$arm" ]; then
  # The example arm config, bundle from /data, 5 Hz (vivid and the engine under emulation are slow).
  sed -e "s|^bundle = .*|bundle = \"$bundle\"|" -e 's|^rate_hz = .*|rate_hz = 5|' \
      -e 's|^deadline_budget_us = .*|deadline_budget_us = 190000|' \
      -e 's|^feedback_timeout_ms = .*|feedback_timeout_ms = 1000|' \
      "$arm" > /tmp/arm.toml
  # The sim arm's firmware answers on vcan0, so the loop runs the policy (it holds without feedback).
  fw=
  if command -v dynamind-sim >/dev/null; then
    dynamind-sim firmware --iface vcan0 --config /tmp/arm.toml --duration-s 120 > /out/firmware.log 2>&1 &
    fw=$!
    sleep 1
  fi
  echo "=== dynamind run --camera $cap"
  t0=$(cut -d' ' -f1 /proc/uptime)
  dynamind run --config /tmp/arm.toml --camera "$cap" --pace camera --ticks 25 \
    --trace /out/camera-run.jsonl > /out/camera-run.log 2>&1
  r=$?
  t1=$(cut -d' ' -f1 /proc/uptime)
  [ -n "$fw" ] && kill "$fw" 2>/dev/null
  cat /out/camera-run.log
  echo "guest-vivid: dynamind run rc=$r in $(awk -v a="$t0" -v b="$t1" 'BEGIN{printf "%.1f", b-a}') s"
  # vivid's output node is a real V4L2 device but no camera: refused at start-up, by name.
  out=$(for d in /sys/class/video4linux/video*; do
    [ "$(cat "$d/name" 2>/dev/null)" = vivid-000-vid-out ] && echo /dev/$(basename "$d") && break
  done)
  if [ -n "$out" ]; then
    dynamind run --config /tmp/arm.toml --camera "$out" --ticks 1 > /tmp/out-node.log 2>&1
    r2=$?
    cat /tmp/out-node.log
    if [ "$r2" -eq 0 ] || ! grep -q "camera $out: not a video capture device" /tmp/out-node.log; then
      echo "guest-vivid: FAIL dynamind run --camera $out (an output node): rc=$r2, no named refusal"
      rc=1
    fi
  fi
  used=$(sed -n 's/.*frames used \([0-9]*\).*/\1/p' /out/camera-run.log)
  # Every tick but the first few must have had a camera frame: the camera paced the loop.
  if [ "$r" -ne 0 ] || [ -z "$used" ] || [ "$used" -lt 20 ]; then
    echo "guest-vivid: FAIL dynamind run --camera: rc=$r, frames used '${used}' (want >= 20 of 25 ticks)"
    rc=1
  fi
fi
exit $rc
