# bash docs/bench/device/launch.sh NAME ARGS...: start `python -m experiments.ARGS` detached, log to runs/NAME.log
source docs/bench/device/setup.sh
name=$1; shift
mkdir -p runs
if run_is_alive "$name"; then echo "[launch] $name already running"; exit 0; fi
date -u +%s > runs/$name.start
setsid nohup python3 -m "$@" --out runs/$name > runs/$name.log 2>&1 < /dev/null &
echo "[launch] $name pid $! : python3 -m $* --out runs/$name"
