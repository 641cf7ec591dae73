//! The blocks a focused update left out of date, found by block (is this one pending?) and by
//! chunk (which are near this point?).

use occmap_octree::BlockIndex;

use occmap_octree::{BlockHashMap, BlockHashSet};

/// Pending blocks. Invariant: `blocks` and the union of `by_chunk`'s lists are the same set, and
/// no list is empty.
#[derive(Clone, Debug, Default)]
pub(crate) struct Pending {
    blocks: BlockHashSet,
    /// Chunk (see [`chunk_of`]) to its pending blocks.
    by_chunk: BlockHashMap<Vec<BlockIndex>>,
    /// Blocks marked so far (never decreases): an unchanged count means no block became
    /// pending in between.
    marked: u64,
}

/// Blocks per chunk edge (the chunk also groups the distance transforms of an update).
pub(crate) const CHUNK_EDGE: i32 = 8;

/// The chunk holding a block.
pub(crate) fn chunk_of(b: BlockIndex) -> [i32; 3] {
    b.map(|c| c.div_euclid(CHUNK_EDGE))
}

impl Pending {
    pub(crate) fn len(&self) -> usize {
        self.blocks.len()
    }

    pub(crate) fn is_empty(&self) -> bool {
        self.blocks.is_empty()
    }

    /// Blocks marked pending so far.
    pub(crate) fn marked(&self) -> u64 {
        self.marked
    }

    pub(crate) fn contains(&self, b: BlockIndex) -> bool {
        self.blocks.contains(&b)
    }

    pub(crate) fn clear(&mut self) {
        self.blocks.clear();
        self.by_chunk.clear();
    }

    /// Marks `b` pending (no-op when it is).
    pub(crate) fn insert(&mut self, b: BlockIndex) {
        if self.blocks.insert(b) {
            self.marked += 1;
            self.by_chunk.entry(chunk_of(b)).or_default().push(b);
        }
    }

    /// Un-marks `b` (no-op when it is not pending).
    pub(crate) fn remove(&mut self, b: BlockIndex) {
        if self.blocks.remove(&b) {
            let chunk = chunk_of(b);
            if let Some(list) = self.by_chunk.get_mut(&chunk) {
                list.retain(|&x| x != b);
                if list.is_empty() {
                    self.by_chunk.remove(&chunk);
                }
            }
        }
    }

    /// Removes every pending block, into `out`.
    pub(crate) fn take_all(&mut self, out: &mut Vec<BlockIndex>) {
        for (_, list) in self.by_chunk.drain() {
            out.extend(list);
        }
        self.blocks.clear();
    }

    /// Removes the pending blocks with `near(b)`, into `out`, looking only in the chunks
    /// `lo ..= hi` (every block with `near(b)` must lie in them).
    pub(crate) fn take_near(
        &mut self,
        lo: [i32; 3],
        hi: [i32; 3],
        near: impl Fn(BlockIndex) -> bool,
        out: &mut Vec<BlockIndex>,
    ) {
        // Chunks in range (at most 2^96: no overflow in i128).
        let span: i128 = (0..3)
            .map(|k| (i128::from(hi[k]) - i128::from(lo[k]) + 1).max(0))
            .product();
        let mut take = |chunk: [i32; 3], by_chunk: &mut BlockHashMap<Vec<BlockIndex>>| {
            let Some(list) = by_chunk.get_mut(&chunk) else {
                return;
            };
            list.retain(|&b| {
                let due = near(b);
                if due {
                    self.blocks.remove(&b);
                    out.push(b);
                }
                !due
            });
            if list.is_empty() {
                by_chunk.remove(&chunk);
            }
        };
        if span <= 0 {
            return;
        }
        if span > self.by_chunk.len() as i128 {
            // Fewer pending chunks than chunks in range: visit those (in a fixed order).
            let mut chunks: Vec<[i32; 3]> = self
                .by_chunk
                .keys()
                .copied()
                .filter(|c| (0..3).all(|k| lo[k] <= c[k] && c[k] <= hi[k]))
                .collect();
            chunks.sort_unstable();
            for c in chunks {
                take(c, &mut self.by_chunk);
            }
        } else {
            for z in lo[2]..=hi[2] {
                for y in lo[1]..=hi[1] {
                    for x in lo[0]..=hi[0] {
                        take([x, y, z], &mut self.by_chunk);
                    }
                }
            }
        }
    }

    /// Removes up to `n` pending blocks, into `out`: chunk by chunk in increasing `chunk_key`,
    /// within a chunk in increasing `block_key` (ties by index: deterministic).
    pub(crate) fn take_first(
        &mut self,
        n: usize,
        chunk_key: impl Fn([i32; 3]) -> f64,
        block_key: impl Fn(BlockIndex) -> f64,
        out: &mut Vec<BlockIndex>,
    ) {
        if n == 0 || self.is_empty() {
            return;
        }
        let mut chunks: Vec<(f64, [i32; 3])> =
            self.by_chunk.keys().map(|k| (chunk_key(*k), *k)).collect();
        chunks.sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then_with(|| a.1.cmp(&b.1)));
        let mut left = n;
        for (_, chunk) in chunks {
            if left == 0 {
                break;
            }
            let Some(list) = self.by_chunk.get_mut(&chunk) else {
                continue;
            };
            if list.len() > left {
                list.sort_unstable_by(|a, b| {
                    block_key(*a)
                        .total_cmp(&block_key(*b))
                        .then_with(|| a.cmp(b))
                });
                for b in list.drain(..left) {
                    self.blocks.remove(&b);
                    out.push(b);
                }
                left = 0;
            } else {
                left -= list.len();
                for &b in list.iter() {
                    self.blocks.remove(&b);
                }
                out.append(list);
                self.by_chunk.remove(&chunk);
            }
        }
    }
}

/// A set of blocks as one 512-bit mask per chunk, for the many repeated insertions of an
/// update's dependants (neighbouring changed blocks share most of them); remembers the last
/// chunk it touched.
#[derive(Debug, Default)]
pub(crate) struct BlockSet {
    /// Chunk to its index in `masks`.
    slots: BlockHashMap<usize>,
    /// Per chunk, in the order of first insertion: the chunk and its mask (bit
    /// `x + 8 y + 64 z` of the block at chunk-local `(x, y, z)`).
    masks: Vec<([i32; 3], [u64; 8])>,
    last: Option<([i32; 3], usize)>,
    len: usize,
}

impl BlockSet {
    pub(crate) fn len(&self) -> usize {
        self.len
    }

    pub(crate) fn insert(&mut self, b: BlockIndex) {
        let chunk = chunk_of(b);
        let slot = match self.last {
            Some((c, slot)) if c == chunk => slot,
            _ => {
                let next = self.masks.len();
                let slot = *self.slots.entry(chunk).or_insert(next);
                if slot == next {
                    self.masks.push((chunk, [0; 8]));
                }
                self.last = Some((chunk, slot));
                slot
            }
        };
        let l = b.map(|c| c.rem_euclid(CHUNK_EDGE) as usize);
        let i = l[0] + 8 * (l[1] + 8 * l[2]);
        let (word, bit) = (&mut self.masks[slot].1[i / 64], 1u64 << (i % 64));
        self.len += usize::from(*word & bit == 0);
        *word |= bit;
    }

    /// The blocks: chunk by chunk in the order of first insertion, in index order within a
    /// chunk.
    pub(crate) fn into_blocks(self) -> Vec<BlockIndex> {
        let mut out = Vec::with_capacity(self.len);
        for (chunk, mask) in &self.masks {
            let base = chunk.map(|c| c * CHUNK_EDGE);
            for (w, &word) in mask.iter().enumerate() {
                let mut bits = word;
                while bits != 0 {
                    let i = 64 * w + bits.trailing_zeros() as usize;
                    bits &= bits - 1;
                    out.push([
                        base[0] + (i % 8) as i32,
                        base[1] + ((i / 8) % 8) as i32,
                        base[2] + (i / 64) as i32,
                    ]);
                }
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn check_invariant(p: &Pending) {
        let listed: usize = p.by_chunk.values().map(Vec::len).sum();
        assert_eq!(listed, p.blocks.len());
        for (chunk, list) in &p.by_chunk {
            assert!(!list.is_empty());
            for b in list {
                assert_eq!(chunk_of(*b), *chunk);
                assert!(p.contains(*b));
            }
        }
    }

    #[test]
    fn a_block_set_holds_each_block_once() {
        let mut set = BlockSet::default();
        let mut want = std::collections::BTreeSet::new();
        let mut state = 3u64;
        for _ in 0..5000 {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let b = [0, 1, 2].map(|k| ((state >> (20 + 7 * k)) % 40) as i32 - 20);
            set.insert(b);
            want.insert(b);
        }
        assert_eq!(set.len(), want.len());
        let mut got = set.into_blocks();
        got.sort_unstable();
        assert_eq!(got, want.into_iter().collect::<Vec<_>>());
    }

    #[test]
    fn near_and_first_take_what_they_say_and_keep_the_rest() {
        let mut p = Pending::default();
        for x in -20..20 {
            for y in -3..3 {
                p.insert([x, y, 0]);
                p.insert([x, y, 0]);
            }
        }
        check_invariant(&p);
        assert_eq!(p.len(), 240);
        // Near the origin: |x| <= 2 and |y| <= 1, from chunks -1 ..= 0 only.
        let near = |b: BlockIndex| b[0].abs() <= 2 && b[1].abs() <= 1;
        let mut out = Vec::new();
        p.take_near([-1, -1, -1], [0, 0, 0], near, &mut out);
        out.sort_unstable();
        let mut want: Vec<BlockIndex> = (-2..=2)
            .flat_map(|x| (-1..=1).map(move |y| [x, y, 0]))
            .collect();
        want.sort_unstable();
        assert_eq!(out, want);
        check_invariant(&p);
        assert_eq!(p.len(), 240 - 15);
        // The same over a huge range of chunks (visits the pending chunks instead).
        let mut again = Vec::new();
        p.take_near([-1 << 20; 3], [1 << 20; 3], near, &mut again);
        assert!(again.is_empty());
        // The 10 with the smallest x, chunk by chunk (chunks ordered by their x).
        let mut first = Vec::new();
        p.take_first(
            10,
            |c| f64::from(c[0]),
            |b| f64::from(b[0]) + 0.01 * f64::from(b[1]),
            &mut first,
        );
        // The nearest chunk is (-3, -1, 0) (ties by index), holding x -20 ..= -17, y -3 ..= -1.
        first.sort_unstable();
        let mut want: Vec<BlockIndex> = (-20..=-18)
            .flat_map(|x| (-3..=-1).map(move |y| [x, y, 0]))
            .chain(std::iter::once([-17, -3, 0]))
            .collect();
        want.sort_unstable();
        assert_eq!(first, want);
        check_invariant(&p);
        // One by one.
        p.remove([10, 2, 0]);
        p.remove([10, 2, 0]);
        p.remove([999, 0, 0]);
        assert!(!p.contains([10, 2, 0]));
        check_invariant(&p);
        let mut rest = Vec::new();
        p.take_all(&mut rest);
        assert_eq!(rest.len(), 240 - 26);
        assert!(p.is_empty());
        check_invariant(&p);
    }
}
