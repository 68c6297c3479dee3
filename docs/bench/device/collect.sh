# bash docs/bench/device/collect.sh NAME: pack runs/NAME's outputs (no checkpoints) and log into $OUT
name=$1
s=$(cat runs/$name.start); e=$(date -u +%s)
echo "[collect] $name: $((e - s)) s from launch"
tar czf $OUT/$name.tar.gz --exclude=checkpoints runs/$name runs/$name.log runs/$name.start
grep -v "warp" runs/$name.log | tail -n 4
