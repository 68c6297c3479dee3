# bash docs/bench/device/collect.sh NAME [SUFFIX]: pack runs/NAME's outputs (no checkpoints) and its log
# into $OUT/NAME[SUFFIX].tar.gz; a run still going is packed as it stands (watch.sh passes _partial).
name=$1; suffix=${2:-}
if [ -e runs/$name.queued ]; then echo "[collect] $name: still queued, nothing to pack"; exit 0; fi
if [ ! -e runs/$name.start ]; then echo "[collect] $name: never queued"; exit 1; fi
s=$(cat runs/$name.start); e=$(stat -c %Y runs/$name.exit 2>/dev/null || date -u +%s)
echo "[collect] $name$suffix: $((e - s)) s from launch, exit status $(cat runs/$name.exit 2>/dev/null || echo 'none yet')"
tar czf $OUT/$name$suffix.tar.gz --exclude=checkpoints \
  $(ls -d runs/$name runs/$name.log runs/$name.start runs/$name.exit runs/queue.log 2>/dev/null)
grep -av "warp" runs/$name.log | tail -n 4
