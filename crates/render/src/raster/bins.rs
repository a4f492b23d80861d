//! Binning of one view's projected splats into 16×16 tiles, each tile's list in depth order.
//!
//! A parallel counting sort: each chunk of splats groups its (tile, splat) entries by tile, in
//! splat order (`ChunkBins`); then each tile, in parallel, gathers its groups from the chunks in
//! chunk order and sorts them by (centre depth, splat index). The result is the total order
//! (tile, depth, index) — the same as one depth sort followed by a stable sort by tile (the WebGPU
//! plan of docs/facts.md §6) — whatever the parallelism, and each tile's sort runs on a list that fits in
//! cache.

use super::{ProjectedChunk, Projections, PROJECTION_CHUNK, TILE};
use rayon::prelude::*;

/// The splats of one view binned into tiles.
#[derive(Clone, Debug, Default)]
pub struct Bins {
    pub tiles_x: usize,
    pub tiles_y: usize,
    /// One entry per (tile, splat) pair: the splat's index, sorted by (tile, centre depth, index).
    pub entries: Vec<u32>,
    /// `[start, end)` of each tile's entries (row-major tiles).
    pub ranges: Vec<(usize, usize)>,
}

impl Bins {
    /// Bytes of its buffers.
    pub fn heap_bytes(&self) -> usize {
        self.entries.len() * std::mem::size_of::<u32>()
            + self.ranges.len() * std::mem::size_of::<(usize, usize)>()
    }

    /// Gathers the chunks' groups tile by tile (parallel over tiles) and sorts each tile's list.
    pub(crate) fn from_chunks(parts: &[ChunkBins], tiles_x: usize, tiles_y: usize) -> Bins {
        let n_tiles = tiles_x * tiles_y;
        let mut ranges = Vec::with_capacity(n_tiles);
        let mut start = 0;
        for t in 0..n_tiles {
            let n: usize = parts.iter().map(|p| p.len(t)).sum();
            ranges.push((start, start + n));
            start += n;
        }
        let mut entries = vec![0u32; start];
        let mut lists: Vec<&mut [u32]> = Vec::with_capacity(n_tiles);
        let mut rest = entries.as_mut_slice();
        for &(s, e) in &ranges {
            let (mine, tail) = std::mem::take(&mut rest).split_at_mut(e - s);
            lists.push(mine);
            rest = tail;
        }
        lists
            .into_par_iter()
            .enumerate()
            .for_each_init(Vec::new, |spare, (t, list)| {
                let mut keys: Vec<(u64, u32)> = Vec::with_capacity(list.len());
                for p in parts {
                    keys.extend_from_slice(p.tile(t));
                }
                // The chunks come in splat order, so the list is in index order: a stable sort by
                // the depth key gives the (depth, index) order.
                radix_sort(&mut keys, spare);
                for (slot, (_, i)) in list.iter_mut().zip(keys) {
                    *slot = i;
                }
            });
        Bins {
            tiles_x,
            tiles_y,
            entries,
            ranges,
        }
    }
}

/// Stable sort of `items` by their `u64` key: a least-significant-digit radix sort on the key's
/// bytes that differ between the items (the depths of one tile share their leading bytes), linear
/// in the list length; short lists use the standard stable sort.
fn radix_sort(items: &mut Vec<(u64, u32)>, spare: &mut Vec<(u64, u32)>) {
    if items.len() <= 64 {
        items.sort_by_key(|x| x.0);
        return;
    }
    let (and, or) = items
        .iter()
        .fold((u64::MAX, 0u64), |(a, o), x| (a & x.0, o | x.0));
    let differ = and ^ or;
    spare.clear();
    spare.resize(items.len(), (0, 0));
    for byte in 0..8 {
        let shift = 8 * byte;
        if (differ >> shift) & 0xff == 0 {
            continue;
        }
        let mut start = [0usize; 256];
        for x in items.iter() {
            start[((x.0 >> shift) & 0xff) as usize] += 1;
        }
        let mut sum = 0;
        for s in start.iter_mut() {
            let n = *s;
            *s = sum;
            sum += n;
        }
        for &x in items.iter() {
            let d = ((x.0 >> shift) & 0xff) as usize;
            spare[start[d]] = x;
            start[d] += 1;
        }
        std::mem::swap(items, spare);
    }
}

/// One chunk of splats' entries grouped by tile, in splat order within a tile.
pub(crate) struct ChunkBins {
    /// `offsets[t]..offsets[t + 1]`: tile `t`'s items.
    offsets: Vec<u32>,
    /// (sort key of the centre depth, splat index).
    items: Vec<(u64, u32)>,
}

impl ChunkBins {
    /// The entries of `chunk` (splats `first..first + chunk.len()`).
    pub(crate) fn new(
        chunk: &ProjectedChunk,
        first: usize,
        tiles_x: usize,
        tiles_y: usize,
    ) -> ChunkBins {
        let n_tiles = tiles_x * tiles_y;
        let mut offsets = vec![0u32; n_tiles + 1];
        for c in &chunk.cold {
            for ty in c.tiles[2]..c.tiles[3] {
                let row = ty as usize * tiles_x;
                for tx in c.tiles[0]..c.tiles[1] {
                    offsets[row + tx as usize + 1] += 1;
                }
            }
        }
        for t in 0..n_tiles {
            offsets[t + 1] += offsets[t];
        }
        let mut cursor = offsets.clone();
        let mut items = vec![(0u64, 0u32); offsets[n_tiles] as usize];
        for (k, (c, h)) in chunk.cold.iter().zip(&chunk.hot).enumerate() {
            if !c.visible() {
                continue;
            }
            // Centre depths are > NEAR > 0 and finite (`project` culls the rest), and positive
            // finite f64 values order as their bit patterns: the key sorts by depth.
            let item = (h.tw.z.to_bits(), (first + k) as u32);
            for ty in c.tiles[2]..c.tiles[3] {
                let row = ty as usize * tiles_x;
                for tx in c.tiles[0]..c.tiles[1] {
                    let t = &mut cursor[row + tx as usize];
                    items[*t as usize] = item;
                    *t += 1;
                }
            }
        }
        ChunkBins { offsets, items }
    }

    fn len(&self, t: usize) -> usize {
        (self.offsets[t + 1] - self.offsets[t]) as usize
    }

    fn tile(&self, t: usize) -> &[(u64, u32)] {
        &self.items[self.offsets[t] as usize..self.offsets[t + 1] as usize]
    }
}

/// Bins the projected splats of one view into 16×16 tiles, sort key (tile, centre depth, index).
pub fn bin(projected: &Projections, width: usize, height: usize) -> Bins {
    let (tiles_x, tiles_y) = (width.div_ceil(TILE), height.div_ceil(TILE));
    let parts: Vec<ChunkBins> = projected
        .chunks
        .par_iter()
        .enumerate()
        .map(|(c, chunk)| ChunkBins::new(chunk, c * PROJECTION_CHUNK, tiles_x, tiles_y))
        .collect();
    Bins::from_chunks(&parts, tiles_x, tiles_y)
}
