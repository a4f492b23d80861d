//! Binning of one view's projected splats into 16×16 tiles, each tile's list in depth order.

use super::{Projections, TILE};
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
}

/// Bins the projected splats of one view into 16×16 tiles, sort key (tile, centre depth, index).
///
/// A counting sort places the entries by tile in index order, then each tile's list is sorted by
/// (depth, index) on its own, in parallel over tiles — the same total order as one depth sort
/// followed by a stable sort by tile (the WebGPU plan of FACTS §6), so the result does not depend on
/// the parallelism, and each tile's sort runs on a list that fits in cache.
pub fn bin(projected: &Projections, width: usize, height: usize) -> Bins {
    let (tiles_x, tiles_y) = (width.div_ceil(TILE), height.div_ceil(TILE));
    let n_tiles = tiles_x * tiles_y;
    let mut counts = vec![0usize; n_tiles];
    for (_, p) in projected.iter() {
        for ty in p.tiles[2]..p.tiles[3] {
            let row = ty as usize * tiles_x;
            for tx in p.tiles[0]..p.tiles[1] {
                counts[row + tx as usize] += 1;
            }
        }
    }
    let mut ranges = vec![(0usize, 0usize); n_tiles];
    let mut cursor = vec![0usize; n_tiles];
    let mut start = 0;
    for t in 0..n_tiles {
        ranges[t] = (start, start + counts[t]);
        cursor[t] = start;
        start += counts[t];
    }
    let mut entries = vec![0u32; start];
    for (i, p) in projected.iter() {
        for ty in p.tiles[2]..p.tiles[3] {
            let row = ty as usize * tiles_x;
            for tx in p.tiles[0]..p.tiles[1] {
                let t = row + tx as usize;
                entries[cursor[t]] = i as u32;
                cursor[t] += 1;
            }
        }
    }
    // Each tile's slice of `entries`, for the parallel sort.
    let mut lists: Vec<&mut [u32]> = Vec::with_capacity(n_tiles);
    let mut rest = entries.as_mut_slice();
    for &(s, e) in &ranges {
        let (mine, tail) = std::mem::take(&mut rest).split_at_mut(e - s);
        lists.push(mine);
        rest = tail;
    }
    lists.into_par_iter().for_each(|list| {
        // Centre depths are > NEAR > 0 and finite (`project` culls the rest), and positive finite
        // f64 values order as their bit patterns: the key sorts by depth, then by index.
        let mut keys: Vec<(u64, u32)> = list
            .iter()
            .map(|&i| (projected.get(i as usize).map_or(0, |p| p.tw.z.to_bits()), i))
            .collect();
        keys.sort_unstable();
        for (slot, (_, k)) in list.iter_mut().zip(keys) {
            *slot = k;
        }
    });
    Bins {
        tiles_x,
        tiles_y,
        entries,
        ranges,
    }
}
