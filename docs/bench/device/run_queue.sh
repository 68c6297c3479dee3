# bash docs/bench/device/run_queue.sh "NAME MODULE ARGS..." ...: the detached runner that
# queue.sh starts (environment from setup.sh); see queue.sh for the state files.
for spec in "$@"; do
  read -r name module args <<< "$spec"
  date -u +%s > runs/$name.start; rm -f runs/$name.queued
  echo "[queue] $(date -u +%T) start $name: python3 -m $module $args --out runs/$name"
  # shellcheck disable=SC2086  # ARGS are split into words on purpose
  python3 -m $module $args --out runs/$name > runs/$name.log 2>&1 < /dev/null
  rc=$?; echo $rc > runs/$name.exit  # its mtime is the end time
  echo "[queue] $(date -u +%T) end $name: exit $rc"
done
