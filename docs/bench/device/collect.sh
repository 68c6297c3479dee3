# bash docs/bench/device/collect.sh NAME [SUFFIX]: pack runs/NAME's outputs (no checkpoints) and its log
# into $OUT/NAME[SUFFIX].tar.gz; a run still going is packed as it stands (watch.sh passes _partial).
name=$1; suffix=${2:-}
s=$(cat runs/$name.start); e=$(date -u +%s)
echo "[collect] $name$suffix: $((e - s)) s from launch"
tar czf $OUT/$name$suffix.tar.gz --exclude=checkpoints runs/$name runs/$name.log runs/$name.start
grep -av "warp" runs/$name.log | tail -n 4
