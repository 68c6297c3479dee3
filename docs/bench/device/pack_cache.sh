# bash docs/bench/device/pack_cache.sh: pack this machine's compilation cache (its entries, not the
# .seeded mark) into $OUT/xla_cache.tar.gz for a later session to carry as `.xla_cache/` (see
# setup.sh). A file back from $OUT may be at most 16 MiB (PACK_CACHE_LIMIT_BYTES): a larger pack
# comes back split into $OUT/xla_cache.tar.gz.part0, .part1, ... (rebuild it with
# `cat xla_cache.tar.gz.part* | tar xz -C .xla_cache`), at most PACK_CACHE_MAX_PARTS (2) of them,
# since the carried cache must fit the 64 MiB carry beside the 34 MiB of wheels; a pack needing
# more parts is dropped, and said so.
source docs/bench/device/setup.sh
limit=${PACK_CACHE_LIMIT_BYTES:-16777216}
max_parts=${PACK_CACHE_MAX_PARTS:-2}
if [ ! -d "$SKEWFIT_JAX_CACHE" ]; then echo "[pack_cache] no cache at $SKEWFIT_JAX_CACHE"; exit 1; fi
pack=$(mktemp)
tar czf "$pack" --exclude=./.seeded -C "$SKEWFIT_JAX_CACHE" .
size=$(stat -c %s "$pack")
entries=$(ls "$SKEWFIT_JAX_CACHE" | grep -c -- "-cache$")
parts=$(( (size + limit - 1) / limit ))
if [ "$parts" -le 1 ]; then
  mv "$pack" "$OUT/xla_cache.tar.gz"; echo "[pack_cache] $entries entries, $size bytes in \$OUT/xla_cache.tar.gz"
elif [ "$parts" -le "$max_parts" ]; then
  split -b "$limit" -d -a 1 "$pack" "$OUT/xla_cache.tar.gz.part"; rm "$pack"
  echo "[pack_cache] $entries entries, $size bytes in $parts parts \$OUT/xla_cache.tar.gz.part0..$(( parts - 1 )) (at most $limit bytes each)"
else
  rm "$pack"; echo "[pack_cache] $entries entries, $size bytes packed: $parts parts of $limit, over $max_parts, not kept"; exit 1
fi
