# bash docs/bench/device/launch.sh NAME MODULE ARGS...: start `python3 -m MODULE ARGS --out runs/NAME`
# detached, logging to runs/NAME.log (a queue of one: queue.sh).
bash docs/bench/device/queue.sh "$*"
