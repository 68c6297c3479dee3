# bash docs/bench/device/bench.sh [ARGS...]: the learner throughput benchmark, log straight to $OUT/bench.log
source docs/bench/device/setup.sh
set -o pipefail
python3 -m experiments.bench_learner --task door --seeds 1 8 --chunks 2 --out runs/bench "$@" 2>&1 \
  | grep --line-buffered -av warp | tee $OUT/bench.log
cp runs/bench/*.json $OUT/ 2>/dev/null; true
