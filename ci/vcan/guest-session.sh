#!/bin/sh
# Guest script of ci/vcan/session.sh: the session tests only (the capture checker's own tests,
# compiled into the same binary through #[path], already run in the vcan_capture step).
rc=0
n=0
for t in /tests/vcan_session-*; do
  [ -x "$t" ] || continue
  n=$((n + 1))
  echo "=== $t"
  "$t" --test-threads=1 --skip capture:: || rc=1
done
[ $n -gt 0 ] || { echo "guest-session: no vcan_session test binary in /tests"; exit 1; }
exit $rc
