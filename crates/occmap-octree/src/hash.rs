//! The one hasher of block indices in the workspace's maps (the occupancy map's blocks and
//! super-blocks, the distance field's blocks and pending sets): a few lines of our own instead
//! of a dependency.
//!
//! The standard SipHash is several times slower on `[i32; 3]` keys, and its resistance to
//! chosen keys is not needed here. Block indices are small integers with strong structure
//! (neighbours differ by one in one axis), so the hash must spread both its low bits (the
//! bucket) and its high bits (hashbrown's control byte): the axes are packed into one word and
//! finished with splitmix64.

use std::collections::{HashMap, HashSet};
use std::hash::{BuildHasherDefault, Hasher};

use crate::BlockIndex;

/// Hasher for block indices (and any small integer keys). Each 32-bit word written is folded in
/// 21 bits apart, so the three axes of a block index land in different bits of the state;
/// [`finish`](Hasher::finish) spreads the state with the splitmix64 finaliser.
#[derive(Clone, Copy, Debug, Default)]
pub struct BlockHasher(u64);

impl BlockHasher {
    #[inline]
    fn add(&mut self, word: u64) {
        self.0 = self.0.rotate_left(21) ^ word;
    }
}

impl Hasher for BlockHasher {
    #[inline]
    fn finish(&self) -> u64 {
        let mut z = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    #[inline]
    fn write(&mut self, bytes: &[u8]) {
        for chunk in bytes.chunks(4) {
            let mut word = [0u8; 4];
            word[..chunk.len()].copy_from_slice(chunk);
            self.add(u64::from(u32::from_le_bytes(word)));
        }
    }

    #[inline]
    fn write_u32(&mut self, i: u32) {
        self.add(u64::from(i));
    }

    #[inline]
    fn write_i32(&mut self, i: i32) {
        self.add(u64::from(i as u32));
    }

    #[inline]
    fn write_u64(&mut self, i: u64) {
        self.add(i);
    }

    #[inline]
    fn write_usize(&mut self, i: usize) {
        self.add(i as u64);
    }
}

/// A hash map keyed by block index (or super-block index), with [`BlockHasher`].
pub type BlockHashMap<V> = HashMap<BlockIndex, V, BuildHasherDefault<BlockHasher>>;

/// A hash set of block indices, with [`BlockHasher`].
pub type BlockHashSet = HashSet<BlockIndex, BuildHasherDefault<BlockHasher>>;

#[cfg(test)]
mod tests {
    use super::*;
    use std::hash::{BuildHasher, Hash};

    fn hash(b: BlockIndex) -> u64 {
        BuildHasherDefault::<BlockHasher>::default().hash_one(b)
    }

    #[test]
    fn neighbouring_blocks_spread_over_buckets_and_control_bytes() {
        // The 32^3 blocks around the origin: their low 10 bits (1024 buckets) and their top 7
        // bits (hashbrown's control byte) are both close to uniform.
        let mut low = vec![0usize; 1024];
        let mut high = [0usize; 128];
        let mut all = std::collections::BTreeSet::new();
        for x in -16..16 {
            for y in -16..16 {
                for z in -16..16 {
                    let h = hash([x, y, z]);
                    low[(h & 1023) as usize] += 1;
                    high[(h >> 57) as usize] += 1;
                    all.insert(h);
                }
            }
        }
        assert_eq!(all.len(), 32 * 32 * 32, "no two of them collide in 64 bits");
        // 32 keys a bucket on average: a uniform hash stays within a few standard deviations.
        let (lo_min, lo_max) = (low.iter().min(), low.iter().max());
        assert!(
            lo_min >= Some(&8) && lo_max <= Some(&64),
            "{lo_min:?} {lo_max:?}"
        );
        let (hi_min, hi_max) = (high.iter().min(), high.iter().max());
        assert!(
            hi_min >= Some(&160) && hi_max <= Some(&352),
            "{hi_min:?} {hi_max:?}"
        );
    }

    #[test]
    fn the_hash_of_a_block_is_the_same_in_every_process_and_version() {
        // Iteration orders (and so any output built by iterating a map, such as a mesh file)
        // depend on it. The values are computed independently (the packing and splitmix64
        // written out in Python from the description above): a change of the hasher, or of
        // how the standard library feeds it an `[i32; 3]`, fails here.
        assert_eq!(hash([0, 0, 0]), 0xdc29_f439_bcbd_da2a);
        assert_eq!(hash([1, -2, 3]), 0xffd3_cea7_e933_2a6b);
        assert_eq!(hash([-7, 100, -3]), 0x8dbe_1564_b6f2_2ee2);
        let mut h = BlockHasher::default();
        [1i32, -2, 3].hash(&mut h);
        assert_eq!(h.finish(), hash([1, -2, 3]));
    }
}
