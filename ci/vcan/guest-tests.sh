#!/bin/sh
# Default guest script: every test binary in /tests, one test thread (they share vcan0).
rc=0
n=0
for t in /tests/*; do
  [ -x "$t" ] || continue
  n=$((n + 1))
  echo "=== $t"
  "$t" --test-threads=1 || rc=1
done
[ $n -gt 0 ] || { echo "guest-tests: no test binaries in /tests"; exit 1; }
exit $rc
