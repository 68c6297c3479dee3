# bash docs/bench/device/watch.sh SECONDS NAME...: print the progress of the detached runs every
# WATCH_POLL_S (default 30) s until all have exited or SECONDS have passed. A run that has exited
# is packed into $OUT/NAME.tar.gz; one still going when SECONDS pass is packed as it stands into
# $OUT/NAME_partial.tar.gz, so that a later call that never comes back (the machine taken back)
# does not lose what was seen.
source docs/bench/device/setup.sh
limit=$1; shift; t0=$(date +%s); poll=${WATCH_POLL_S:-30}
declare -A done_runs
while :; do
  alive=()
  for name in "$@"; do
    if run_is_alive "$name"; then alive+=("$name")
      if [ -e "runs/$name.queued" ]; then line="(queued)"
      else line=$(grep -as "^\[\|Error" runs/$name.log | tail -n 1); fi  # the programs' own lines start with [tag]
      echo "[$(( $(date +%s) - t0 ))s] $name: ${line:0:230}"
    elif [ -z "${done_runs[$name]:-}" ]; then done_runs[$name]=1; bash docs/bench/device/collect.sh "$name"; fi
  done
  [ ${#alive[@]} = 0 ] && break
  if [ $(( $(date +%s) - t0 )) -ge "$limit" ]; then
    for name in "${alive[@]}"; do bash docs/bench/device/collect.sh "$name" _partial; done
    break
  fi
  left=$(( limit - ($(date +%s) - t0) )); sleep $(( left < poll ? left : poll ))  # end on time
done
