# bash docs/bench/device/watch.sh SECONDS NAME...: print progress of the detached runs until all exit or SECONDS pass;
# collect each run once its process exits.
source docs/bench/device/setup.sh
limit=$1; shift; t0=$(date +%s)
declare -A seen
while :; do
  alive=0
  for name in "$@"; do
    if pgrep -f "out runs/$name" >/dev/null; then alive=1;
      line=$(grep -a "chunk\|compiled\|Error\|error" runs/$name.log | tail -n 1)
      echo "[$(( $(date +%s) - t0 ))s] $name: ${line:0:230}"
    elif [ -z "${seen[$name]}" ]; then seen[$name]=1; bash docs/bench/device/collect.sh $name; fi
  done
  [ $alive = 0 ] && break
  [ $(( $(date +%s) - t0 )) -ge $limit ] && break
  sleep 30
done
