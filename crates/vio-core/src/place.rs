//! Place recognition: which earlier keyframes saw what a frame sees, from their binary
//! descriptors ([`crate::frontend::describe`]), without a trained vocabulary.
//!
//! The index is locality-sensitive hashing on bit sampling (Indyk and Motwani, STOC 1998;
//! the Hamming-space scheme of Gionis, Indyk and Motwani, VLDB 1999): each of `tables` hash
//! tables keys a descriptor by `bits_per_key` of its bits at fixed, seeded positions. Two
//! descriptors `d` bits apart share a table's key with probability `(1 - d/256)^k`: about 0.18
//! for `d = 30`, `k = 14`, so at least one of 16 tables holds a true match with probability
//! 0.95, while two unrelated descriptors (`d ≈ 128`) collide in a table once in 16 384. A
//! query's descriptors vote for the keyframes where they find a descriptor within
//! `max_distance`; candidates are the keyframes with the most votes. Nothing is trained, so
//! nothing has to be shipped or regenerated, and the same insertions give the same answers.
//!
//! ```
//! use vio_core::frontend::describe::Descriptor;
//! use vio_core::place::{PlaceIndex, PlaceSettings};
//!
//! // Three keyframes of distinct (here arbitrary) descriptors.
//! let keyframe = |k: u64| -> Vec<Descriptor> {
//!     (0..60u64)
//!         .map(|i| {
//!             let x = (k * 1000 + i).wrapping_mul(0x9E37_79B9_7F4A_7C15);
//!             Descriptor([x, x.rotate_left(17), x.rotate_left(31) ^ k, !x])
//!         })
//!         .collect()
//! };
//! let mut index = PlaceIndex::new(PlaceSettings::default());
//! for k in 0..3 {
//!     index.insert(keyframe(k));
//! }
//! // The same view again: keyframe 1 is the best candidate among the first three.
//! let found = index.query(&keyframe(1), 3);
//! assert_eq!(found[0].keyframe, 1);
//! assert_eq!(found[0].score, 60);
//! ```

use std::collections::HashMap;

use crate::frontend::describe::{DESCRIPTOR_BITS, Descriptor, splitmix64};

/// Settings of a [`PlaceIndex`]. `Default`: 16 tables of 14-bit keys, matches within 50
/// bits, candidates with at least 20 votes (`benches/place.rs`: 14-bit keys query 2.3x
/// faster than 12-bit ones on rendered depot views, 16-bit ones 15 % faster still).
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(default, deny_unknown_fields)
)]
pub struct PlaceSettings {
    /// Hash tables.
    pub tables: usize,
    /// Bits in a table's key (1-32).
    pub bits_per_key: usize,
    /// A descriptor matches one of a keyframe within this Hamming distance.
    pub max_distance: u32,
    /// A keyframe is a candidate with at least this many of the query's descriptors matched.
    pub min_score: usize,
    /// Buckets holding more descriptors than this are skipped by a query (keys of bits that
    /// many descriptors share: they vote for everything and cost the most).
    pub max_bucket: usize,
}

impl Default for PlaceSettings {
    fn default() -> Self {
        Self {
            tables: 16,
            bits_per_key: 14,
            max_distance: 50,
            min_score: 20,
            max_bucket: 512,
        }
    }
}

/// A keyframe that may show the query's place.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Candidate {
    /// Its number (the order of [`PlaceIndex::insert`]).
    pub keyframe: usize,
    /// The query's descriptors matched in it.
    pub score: usize,
    /// `(query descriptor, keyframe descriptor)` index pairs: each query descriptor with its
    /// nearest match in the keyframe, for the geometric verification.
    pub matches: Vec<(usize, usize)>,
}

/// Keyframes' descriptors, indexed for [`PlaceIndex::query`].
#[derive(Clone, Debug)]
pub struct PlaceIndex {
    settings: PlaceSettings,
    /// Each table's bit positions.
    keys: Vec<Vec<u32>>,
    /// Each table: key → `(keyframe, descriptor index)`.
    tables: Vec<HashMap<u32, Vec<(u32, u32)>>>,
    keyframes: Vec<Vec<Descriptor>>,
}

impl PlaceIndex {
    /// An empty index; the key bits are drawn from a fixed seed (every index draws the
    /// same). `bits_per_key` is clamped to 1-32.
    #[must_use]
    pub fn new(settings: PlaceSettings) -> Self {
        let bits = settings.bits_per_key.clamp(1, 32);
        let mut state = 0x91AC_E5EE_u64;
        let keys = (0..settings.tables)
            .map(|_| {
                // Distinct positions by a partial Fisher-Yates shuffle of the 256.
                let mut positions: Vec<u32> = (0..DESCRIPTOR_BITS as u32).collect();
                for i in 0..bits {
                    let j = i + (splitmix64(&mut state) % (DESCRIPTOR_BITS - i) as u64) as usize;
                    positions.swap(i, j);
                }
                positions.truncate(bits);
                positions
            })
            .collect();
        Self {
            settings: PlaceSettings {
                bits_per_key: bits,
                ..settings
            },
            keys,
            tables: vec![HashMap::new(); settings.tables],
            keyframes: Vec::new(),
        }
    }

    fn key(positions: &[u32], d: &Descriptor) -> u32 {
        positions.iter().enumerate().fold(0, |key, (i, &p)| {
            let bit = (d.0[(p / 64) as usize] >> (p % 64)) & 1;
            key | ((bit as u32) << i)
        })
    }

    /// Adds a keyframe's descriptors; returns its number.
    pub fn insert(&mut self, descriptors: Vec<Descriptor>) -> usize {
        let id = self.keyframes.len();
        for (positions, table) in self.keys.iter().zip(&mut self.tables) {
            for (i, d) in descriptors.iter().enumerate() {
                table
                    .entry(Self::key(positions, d))
                    .or_default()
                    .push((id as u32, i as u32));
            }
        }
        self.keyframes.push(descriptors);
        id
    }

    /// Keyframes indexed.
    #[must_use]
    pub fn len(&self) -> usize {
        self.keyframes.len()
    }

    /// Whether no keyframe is indexed.
    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.keyframes.is_empty()
    }

    /// A keyframe's descriptors.
    #[must_use]
    pub fn descriptors(&self, keyframe: usize) -> Option<&[Descriptor]> {
        self.keyframes.get(keyframe).map(Vec::as_slice)
    }

    /// The keyframes numbered below `before` (the recent ones are excluded by the caller's
    /// choice of `before`) in which at least `min_score` of `descriptors` find a match,
    /// the best first (ties: the older first).
    #[must_use]
    pub fn query(&self, descriptors: &[Descriptor], before: usize) -> Vec<Candidate> {
        // Per keyframe, each query descriptor's nearest match within reach (the smallest
        // distance, then the lowest index), in query order: the query descriptors are taken
        // in turn, so a keyframe's newest entry is the current descriptor's, if it has one (a
        // pair found in several tables is the same pair). No sort: one pass over the hits.
        let before = before.min(self.keyframes.len());
        let mut matched: Vec<Vec<(u32, u32, u32)>> = vec![Vec::new(); before];
        for (q, d) in descriptors.iter().enumerate() {
            let q = q as u32;
            for (positions, table) in self.keys.iter().zip(&self.tables) {
                let Some(bucket) = table.get(&Self::key(positions, d)) else {
                    continue;
                };
                // A bucket far fuller than a place's few views fill says little (a key of
                // common bits), and costs the most: skipped, as a vocabulary's stop words.
                if bucket.len() > self.settings.max_bucket {
                    continue;
                }
                for &(kf, i) in bucket {
                    let (Some(list), Some(other)) = (
                        matched.get_mut(kf as usize),
                        self.keyframes
                            .get(kf as usize)
                            .and_then(|k| k.get(i as usize)),
                    ) else {
                        continue;
                    };
                    let distance = d.distance(other);
                    if distance > self.settings.max_distance {
                        continue;
                    }
                    match list.last_mut() {
                        Some(last) if last.0 == q => {
                            if (distance, i) < (last.1, last.2) {
                                *last = (q, distance, i);
                            }
                        }
                        _ => list.push((q, distance, i)),
                    }
                }
            }
        }
        let mut candidates: Vec<Candidate> = matched
            .into_iter()
            .enumerate()
            .filter(|(_, list)| list.len() >= self.settings.min_score)
            .map(|(keyframe, list)| Candidate {
                keyframe,
                score: list.len(),
                matches: list.iter().map(|m| (m.0 as usize, m.2 as usize)).collect(),
            })
            .collect();
        candidates.sort_by(|a, b| b.score.cmp(&a.score).then(a.keyframe.cmp(&b.keyframe)));
        candidates
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn random_descriptor(state: &mut u64) -> Descriptor {
        Descriptor(std::array::from_fn(|_| splitmix64(state)))
    }

    /// `d` with `flips` of its bits flipped at seeded positions.
    fn noisy(d: &Descriptor, flips: u32, state: &mut u64) -> Descriptor {
        let mut out = *d;
        let mut flipped = 0;
        while flipped < flips {
            let p = (splitmix64(state) % DESCRIPTOR_BITS as u64) as usize;
            let before = out.0[p / 64];
            out.0[p / 64] ^= 1 << (p % 64);
            flipped += u32::from(out.0[p / 64] != before);
        }
        out
    }

    #[test]
    fn a_revisit_finds_its_keyframe_through_noise_and_new_features_and_nothing_else_scores() {
        let mut state = 42;
        let keyframes: Vec<Vec<Descriptor>> = (0..300)
            .map(|_| (0..150).map(|_| random_descriptor(&mut state)).collect())
            .collect();
        let mut index = PlaceIndex::new(PlaceSettings::default());
        for k in &keyframes {
            index.insert(k.clone());
        }
        assert_eq!(index.len(), 300);
        for target in [0usize, 77, 123, 299] {
            // The place seen again: 60 % of its features, 25-35 bits off each, the rest new.
            let query: Vec<Descriptor> = keyframes[target]
                .iter()
                .enumerate()
                .map(|(i, d)| {
                    if i % 5 < 3 {
                        let flips = 25 + (i % 11) as u32;
                        noisy(d, flips, &mut state)
                    } else {
                        random_descriptor(&mut state)
                    }
                })
                .collect();
            let found = index.query(&query, 300);
            assert_eq!(
                found[0].keyframe,
                target,
                "{:?}",
                &found[..found.len().min(3)]
            );
            // Most of the 90 revisited features are found, each with its own match.
            assert!(found[0].score >= 80, "{}", found[0].score);
            assert!(found[0].matches.iter().all(|&(q, i)| q == i && q % 5 < 3));
            // No other keyframe is a candidate.
            assert_eq!(found.len(), 1, "{found:?}");
            // Excluded as too recent: not found.
            assert!(
                index
                    .query(&query, target)
                    .iter()
                    .all(|c| c.keyframe != target)
            );
        }
        // A place never seen: no candidate.
        let unseen: Vec<Descriptor> = (0..150).map(|_| random_descriptor(&mut state)).collect();
        assert!(index.query(&unseen, 300).is_empty());
    }

    #[test]
    fn keys_take_distinct_bits_and_every_index_draws_the_same() {
        let a = PlaceIndex::new(PlaceSettings::default());
        let b = PlaceIndex::new(PlaceSettings::default());
        assert_eq!(a.keys, b.keys);
        for positions in &a.keys {
            let mut sorted = positions.clone();
            sorted.sort_unstable();
            sorted.dedup();
            assert_eq!(sorted.len(), 14);
            assert!(sorted.iter().all(|&p| p < 256));
        }
        let wide = PlaceIndex::new(PlaceSettings {
            bits_per_key: 99,
            ..PlaceSettings::default()
        });
        assert!(wide.keys.iter().all(|k| k.len() == 32));
    }
}
