# bash docs/bench/device/queue.sh "NAME MODULE ARGS..." ["NAME MODULE ARGS..." ...]: run the
# given programs one after another (a GPU runs one paper program at a time at full speed) in
# one detached process that outlives the call: `python3 -m MODULE ARGS --out runs/NAME`,
# logging to runs/NAME.log. State is kept in files that watch.sh reads: runs/NAME.queued
# (waiting), runs/NAME.start (launch time, epoch s), runs/NAME.exit (exit status; its mtime is the end).
# One that fails does not stop the queue. Queue a device session's whole plan in its first
# call, then collect with back-to-back watch.sh calls: no device time idles between programs.
source docs/bench/device/setup.sh
mkdir -p runs
specs=()
for spec in "$@"; do
  name=${spec%% *}
  if [ -e runs/$name.queued ] || [ -e runs/$name.start ]; then echo "[queue] $name already queued or run: skipped"; continue; fi
  touch runs/$name.queued; specs+=("$spec")
done
[ ${#specs[@]} = 0 ] && exit 0
setsid nohup bash docs/bench/device/run_queue.sh "${specs[@]}" >> runs/queue.log 2>&1 < /dev/null &
echo "[queue] pid $!: ${specs[*]}"
