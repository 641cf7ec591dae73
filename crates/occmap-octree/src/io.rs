//! Save and load: a versioned little-endian binary format with a CRC32 checksum.
//!
//! Layout (version 2; version 1 files, without the `carve_beyond_max_range` byte, are still
//! read, with that setting off as it was then):
//!
//! | bytes | content |
//! |---|---|
//! | 8 | magic `OCCMAPv\0` |
//! | 4 | format version (`u32`) |
//! | 65 | settings: `resolution_m` f64, hit / miss / min / max f32, `min_range_m`, `max_range_m`, `noise_sigma_at_1m_m`, `occupied_band_sigmas`, `occupied_band_min_m` f64, `parallel` u8, `carve_beyond_max_range` u8 (66 bytes) |
//! | 8 | revision (`u64`) |
//! | 8 | block count (`u64`) |
//! | per block | index `3 x i32`, `changed_at` u64, kind u8 (0 coarse, 1 dense), 1 or 512 `f32` |
//! | 4 | CRC32 of all preceding bytes |
//!
//! Blocks are written in index order, so equal maps give equal files.

use std::io::{Read, Write};
use std::path::Path;

use crate::map::{Block, OccupancyMap, Voxels};
use crate::{BLOCK_VOXELS, BlockIndex, MapError, MapSettings};

const MAGIC: &[u8; 8] = b"OCCMAPv\0";
/// The map file format version this crate writes and reads.
pub const FORMAT_VERSION: u32 = 2;
const BLOCK_HEADER: usize = 12 + 8 + 1;

struct Reader<'a> {
    bytes: &'a [u8],
    pos: usize,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8], MapError> {
        let end = self
            .pos
            .checked_add(n)
            .filter(|e| *e <= self.bytes.len())
            .ok_or(MapError::Truncated {
                offset: self.pos,
                needed: n.saturating_sub(self.bytes.len() - self.pos),
            })?;
        let s = self.bytes.get(self.pos..end).unwrap_or_default();
        self.pos = end;
        Ok(s)
    }
    fn array<const N: usize>(&mut self) -> Result<[u8; N], MapError> {
        let mut a = [0u8; N];
        a.copy_from_slice(self.take(N)?);
        Ok(a)
    }
    fn u8(&mut self) -> Result<u8, MapError> {
        Ok(self.array::<1>()?[0])
    }
    fn flag(&mut self, name: &str) -> Result<bool, MapError> {
        match self.u8()? {
            0 => Ok(false),
            1 => Ok(true),
            v => Err(MapError::Corrupt(format!("{name} flag {v}"))),
        }
    }
    fn u32(&mut self) -> Result<u32, MapError> {
        Ok(u32::from_le_bytes(self.array()?))
    }
    fn i32(&mut self) -> Result<i32, MapError> {
        Ok(i32::from_le_bytes(self.array()?))
    }
    fn u64(&mut self) -> Result<u64, MapError> {
        Ok(u64::from_le_bytes(self.array()?))
    }
    fn f32(&mut self) -> Result<f32, MapError> {
        Ok(f32::from_le_bytes(self.array()?))
    }
    fn f64(&mut self) -> Result<f64, MapError> {
        Ok(f64::from_le_bytes(self.array()?))
    }
    fn remaining(&self) -> usize {
        self.bytes.len() - self.pos
    }
}

impl OccupancyMap {
    /// The map as bytes of the versioned file format (see the [`io`](crate::io) module docs).
    #[must_use]
    pub fn to_bytes(&self) -> Vec<u8> {
        let s = &self.settings;
        let dense = self.block_count() - self.coarse_block_count();
        let mut out = Vec::with_capacity(
            128 + self.block_count() * (BLOCK_HEADER + 4) + dense * 4 * BLOCK_VOXELS,
        );
        out.extend_from_slice(MAGIC);
        out.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
        out.extend_from_slice(&s.resolution_m.to_le_bytes());
        for v in [
            s.log_odds_hit,
            s.log_odds_miss,
            s.log_odds_min,
            s.log_odds_max,
        ] {
            out.extend_from_slice(&v.to_le_bytes());
        }
        for v in [
            s.min_range_m,
            s.max_range_m,
            s.noise_sigma_at_1m_m,
            s.occupied_band_sigmas,
            s.occupied_band_min_m,
        ] {
            out.extend_from_slice(&v.to_le_bytes());
        }
        out.push(u8::from(s.parallel));
        out.push(u8::from(s.carve_beyond_max_range));
        out.extend_from_slice(&self.revision.to_le_bytes());
        out.extend_from_slice(&(self.blocks.len() as u64).to_le_bytes());
        let mut keys: Vec<&BlockIndex> = self.blocks.keys().collect();
        keys.sort_unstable();
        for k in keys {
            let Some(b) = self.blocks.get(k) else {
                continue;
            };
            for c in k {
                out.extend_from_slice(&c.to_le_bytes());
            }
            out.extend_from_slice(&b.changed_at.to_le_bytes());
            match &b.voxels {
                Voxels::Uniform(v) => {
                    out.push(0);
                    out.extend_from_slice(&v.to_le_bytes());
                }
                Voxels::Dense(d) => {
                    out.push(1);
                    for v in d.iter() {
                        out.extend_from_slice(&v.to_le_bytes());
                    }
                }
            }
        }
        let crc = crc32fast::hash(&out);
        out.extend_from_slice(&crc.to_le_bytes());
        out
    }

    /// Reads a map from bytes of the file format; any truncation, corruption or
    /// inconsistency is an error.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, MapError> {
        if bytes.len() < MAGIC.len() + 4 {
            return Err(MapError::Truncated {
                offset: 0,
                needed: MAGIC.len() + 4 - bytes.len(),
            });
        }
        if bytes.get(..MAGIC.len()) != Some(&MAGIC[..]) {
            return Err(MapError::BadMagic);
        }
        let mut r = Reader {
            bytes,
            pos: MAGIC.len(),
        };
        let version = r.u32()?;
        if version != FORMAT_VERSION && version != 1 {
            return Err(MapError::UnsupportedVersion {
                found: version,
                supported: FORMAT_VERSION,
            });
        }
        let body_len = bytes.len().checked_sub(4).ok_or(MapError::Truncated {
            offset: bytes.len(),
            needed: 4,
        })?;
        let (body, tail) = bytes.split_at(body_len);
        let mut stored = [0u8; 4];
        stored.copy_from_slice(tail);
        let stored = u32::from_le_bytes(stored);
        let computed = crc32fast::hash(body);
        if stored != computed {
            return Err(MapError::ChecksumMismatch { stored, computed });
        }
        let mut r = Reader {
            bytes: body,
            pos: r.pos,
        };
        let settings = MapSettings {
            resolution_m: r.f64()?,
            log_odds_hit: r.f32()?,
            log_odds_miss: r.f32()?,
            log_odds_min: r.f32()?,
            log_odds_max: r.f32()?,
            min_range_m: r.f64()?,
            max_range_m: r.f64()?,
            noise_sigma_at_1m_m: r.f64()?,
            occupied_band_sigmas: r.f64()?,
            occupied_band_min_m: r.f64()?,
            parallel: r.flag("parallel")?,
            carve_beyond_max_range: if version >= 2 {
                r.flag("carve_beyond_max_range")?
            } else {
                false
            },
        };
        let mut map = OccupancyMap::new(settings)?;
        map.revision = r.u64()?;
        let count = r.u64()?;
        if count > (r.remaining() / (BLOCK_HEADER + 4)) as u64 {
            return Err(MapError::Corrupt(format!(
                "{count} blocks cannot fit in {} bytes",
                r.remaining()
            )));
        }
        map.blocks.reserve(count as usize);
        let (lo, hi) = (settings.log_odds_min, settings.log_odds_max);
        let check = |v: f32| {
            if v.is_finite() && v >= lo && v <= hi {
                Ok(v)
            } else {
                Err(MapError::Corrupt(format!(
                    "log-odds {v} outside [{lo}, {hi}]"
                )))
            }
        };
        for _ in 0..count {
            let index = [r.i32()?, r.i32()?, r.i32()?];
            let changed_at = r.u64()?;
            if changed_at > map.revision {
                return Err(MapError::Corrupt(format!(
                    "block {index:?} changed at revision {changed_at} > map revision {}",
                    map.revision
                )));
            }
            let block = match r.u8()? {
                0 => Block::uniform(check(r.f32()?)?, changed_at),
                1 => {
                    let mut values = [0.0f32; BLOCK_VOXELS];
                    for v in &mut values {
                        *v = check(r.f32()?)?;
                    }
                    let b = Block::from_values(&values, changed_at);
                    if b.is_uniform() {
                        return Err(MapError::Corrupt(format!(
                            "dense block {index:?} is uniform"
                        )));
                    }
                    b
                }
                k => return Err(MapError::Corrupt(format!("block kind {k}"))),
            };
            if map.blocks.insert(index, block).is_some() {
                return Err(MapError::Corrupt(format!("block {index:?} twice")));
            }
        }
        if r.remaining() != 0 {
            return Err(MapError::Corrupt(format!(
                "{} trailing bytes",
                r.remaining()
            )));
        }
        map.rebuild_summaries();
        Ok(map)
    }

    /// Writes the map in the file format.
    pub fn save(&self, mut writer: impl Write) -> Result<(), MapError> {
        writer.write_all(&self.to_bytes())?;
        writer.flush()?;
        Ok(())
    }

    /// Reads a map in the file format.
    pub fn load(mut reader: impl Read) -> Result<Self, MapError> {
        let mut bytes = Vec::new();
        reader.read_to_end(&mut bytes)?;
        Self::from_bytes(&bytes)
    }

    /// Writes the map to a file.
    pub fn save_file(&self, path: impl AsRef<Path>) -> Result<(), MapError> {
        std::fs::write(path, self.to_bytes())?;
        Ok(())
    }

    /// Reads a map from a file.
    pub fn load_file(path: impl AsRef<Path>) -> Result<Self, MapError> {
        Self::from_bytes(&std::fs::read(path)?)
    }
}

#[cfg(test)]
mod tests {
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::*;
    use crate::OccupancySource;
    use crate::integrate_tests::{poses, room, small_camera};
    use sim_sensors::{DepthCamera, DepthSettings};

    fn sample_map() -> OccupancyMap {
        let mut map = OccupancyMap::new(MapSettings {
            max_range_m: 4.0,
            ..Default::default()
        })
        .unwrap();
        let cam = DepthCamera::new(small_camera(), DepthSettings::default()).unwrap();
        let world = room();
        for (i, t) in poses().iter().take(2).enumerate() {
            let depth = cam.render_frame(&world, t, i as u64);
            let _ = map.integrate(&depth, &small_camera(), t).unwrap();
        }
        map.set_voxel_log_odds([-300, 5, 7], 1.0);
        map
    }

    #[test]
    fn load_of_save_is_the_same_map() {
        let map = sample_map();
        assert!(map.coarse_block_count() > 0 && map.coarse_block_count() < map.block_count());
        let bytes = map.to_bytes();
        let back = OccupancyMap::from_bytes(&bytes).unwrap();
        assert_eq!(back, map);
        assert_eq!(back.to_bytes(), bytes, "deterministic");
        for b in map.blocks.keys() {
            assert_eq!(back.block_summary(*b), map.block_summary(*b));
            let s = crate::super_of_block(*b);
            assert_eq!(back.super_block_summary(s), map.super_block_summary(s));
        }
        let mut changed = Vec::new();
        back.changed_blocks_since(1, &mut changed);
        assert!(!changed.is_empty());
        // Through a file too.
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("map.occ");
        map.save_file(&path).unwrap();
        assert_eq!(OccupancyMap::load_file(&path).unwrap(), map);
        let empty = OccupancyMap::new(MapSettings::default()).unwrap();
        assert_eq!(OccupancyMap::from_bytes(&empty.to_bytes()).unwrap(), empty);
    }

    #[test]
    fn truncated_or_corrupted_files_are_errors() {
        let bytes = sample_map().to_bytes();
        // Every truncation.
        for len in (0..bytes.len())
            .step_by(97)
            .chain(bytes.len() - 8..bytes.len())
        {
            assert!(
                OccupancyMap::from_bytes(&bytes[..len]).is_err(),
                "length {len}"
            );
        }
        // Byte flips at many positions, including the whole header.
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let positions: Vec<usize> = (0..120)
            .chain((0..400).map(|_| rng.random_range(0..bytes.len())))
            .collect();
        for pos in positions {
            let mut b = bytes.clone();
            b[pos] ^= 1 << rng.random_range(0..8);
            assert!(OccupancyMap::from_bytes(&b).is_err(), "flip at {pos}");
        }
        // Garbage with a valid checksum is still rejected without panicking.
        for seed in 0..200u64 {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let n = rng.random_range(0..300);
            let mut b = bytes[..12].to_vec();
            b.extend((0..n).map(|_| rng.random::<u8>()));
            let crc = crc32fast::hash(&b);
            b.extend_from_slice(&crc.to_le_bytes());
            let _ = OccupancyMap::from_bytes(&b);
        }
        assert!(matches!(
            OccupancyMap::from_bytes(b"NOTAMAP!xxxxxxxx"),
            Err(MapError::BadMagic)
        ));
        let mut v3 = bytes.clone();
        v3[8] = 3;
        assert!(matches!(
            OccupancyMap::from_bytes(&v3),
            Err(MapError::UnsupportedVersion { found: 3, .. })
        ));
    }

    /// A version 1 file (no `carve_beyond_max_range` byte) reads with that setting off.
    #[test]
    fn version_1_files_are_read() {
        let map = sample_map();
        let bytes = map.to_bytes();
        // The settings end 12 + 65 bytes in; byte 77 is the new flag.
        let mut v1 = bytes[..bytes.len() - 4].to_vec();
        v1[8..12].copy_from_slice(&1u32.to_le_bytes());
        v1.remove(12 + 65);
        let crc = crc32fast::hash(&v1);
        v1.extend_from_slice(&crc.to_le_bytes());
        let back = OccupancyMap::from_bytes(&v1).unwrap();
        assert!(!back.settings().carve_beyond_max_range);
        assert_eq!(
            MapSettings {
                carve_beyond_max_range: map.settings().carve_beyond_max_range,
                ..*back.settings()
            },
            *map.settings()
        );
        let (a, b) = (back.to_bytes(), map.to_bytes());
        let first_difference = a[12 + 66..a.len() - 4]
            .iter()
            .zip(&b[12 + 66..b.len() - 4])
            .position(|(x, y)| x != y);
        assert_eq!(first_difference, None);
        assert_eq!(a.len(), b.len());
    }

    #[test]
    fn inconsistent_content_with_a_valid_checksum_is_rejected() {
        let map = sample_map();
        let bytes = map.to_bytes();
        let body = &bytes[..bytes.len() - 4];
        let reseal = |mut b: Vec<u8>| {
            let crc = crc32fast::hash(&b);
            b.extend_from_slice(&crc.to_le_bytes());
            b
        };
        // A NaN resolution.
        let mut b = body.to_vec();
        b[12..20].copy_from_slice(&f64::NAN.to_le_bytes());
        assert!(matches!(
            OccupancyMap::from_bytes(&reseal(b)),
            Err(MapError::InvalidSetting { .. })
        ));
        // A huge block count.
        let mut b = body.to_vec();
        b[85..93].copy_from_slice(&u64::MAX.to_le_bytes());
        assert!(matches!(
            OccupancyMap::from_bytes(&reseal(b)),
            Err(MapError::Corrupt(_))
        ));
        // A value out of the clamp range in the first block.
        let mut b = body.to_vec();
        b[93 + 21..93 + 25].copy_from_slice(&100.0f32.to_le_bytes());
        assert!(matches!(
            OccupancyMap::from_bytes(&reseal(b)),
            Err(MapError::Corrupt(_))
        ));
        // Trailing bytes.
        let mut b = body.to_vec();
        b.push(0);
        assert!(matches!(
            OccupancyMap::from_bytes(&reseal(b)),
            Err(MapError::Corrupt(_))
        ));
    }
}
