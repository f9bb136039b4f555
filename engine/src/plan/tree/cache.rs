//! The CPU tree's surface cache: slot surfaces of earlier rounds, kept by node id, so that
//! a round materialises each parent from its deepest cached ancestor instead of from the
//! root (a parent drawn this round is most often a child of one drawn last round: one
//! shot to apply instead of its whole path). Bounded: at most [`SurfaceCache::capacity`]
//! surfaces, least recently used evicted first. The cache changes how a surface is built,
//! never its bits (see [`super::materialize`]).

use super::{Node, MAX_DEPTH};

/// Most bytes the cache may hold.
const CACHE_BYTES: usize = 32 << 20;
/// An entry (or a node's entry) that holds nothing.
const EMPTY: u32 = u32::MAX;

/// Surfaces of earlier rounds' slots.
pub(super) struct SurfaceCache {
    n_cells: usize,
    /// `capacity × n_cells` heights.
    surfaces: Vec<f32>,
    /// Node id per entry, or [`EMPTY`].
    ids: Vec<u32>,
    /// Round (plus one) each entry was last used in; 0 = never.
    used: Vec<u32>,
    /// Entry per node id, or [`EMPTY`].
    entry_of: Vec<u32>,
}

impl SurfaceCache {
    /// A cache for a tree of `nodes_max` nodes drawing `parents` parents per round.
    pub(super) fn new(n_cells: usize, parents: usize, nodes_max: usize) -> Self {
        let capacity = (4 * parents).min(CACHE_BYTES / (4 * n_cells.max(1))).max(1);
        SurfaceCache {
            n_cells,
            surfaces: vec![0.0; capacity * n_cells],
            ids: vec![EMPTY; capacity],
            used: vec![0; capacity],
            entry_of: vec![EMPTY; nodes_max],
        }
    }

    /// Surfaces the cache holds at most.
    pub(super) fn capacity(&self) -> usize {
        self.ids.len()
    }

    /// The deepest cached node on slot `s`'s path (itself included): its entry and depth.
    pub(super) fn nearest(&self, nodes: &[Node], slots: &[u32], paths: &[u32], s: usize) -> Option<(usize, usize)> {
        let depth = nodes[slots[s] as usize].depth as usize;
        (1..=depth).rev().find_map(|k| {
            let id = paths[s * MAX_DEPTH + k - 1] as usize;
            let e = *self.entry_of.get(id)?;
            (e != EMPTY).then_some((e as usize, k))
        })
    }

    /// Entry `e`'s surface.
    pub(super) fn surface(&self, e: usize) -> &[f32] {
        &self.surfaces[e * self.n_cells..(e + 1) * self.n_cells]
    }

    /// Marks entry `e` used in `round`.
    pub(super) fn touch(&mut self, e: usize, round: u32) {
        self.used[e] = round + 1;
    }

    /// Keeps `surface` as node `id`'s (no-op if cached), evicting the least recently used
    /// entry not used in `round`.
    pub(super) fn insert(&mut self, id: u32, surface: &[f32], round: u32) {
        if self.entry_of.get(id as usize).is_none_or(|&e| e != EMPTY) {
            return;
        }
        let Some(e) = (0..self.capacity())
            .filter(|&e| self.used[e] <= round)
            .min_by_key(|&e| self.used[e])
        else {
            return;
        };
        if self.ids[e] != EMPTY {
            self.entry_of[self.ids[e] as usize] = EMPTY;
        }
        self.ids[e] = id;
        self.entry_of[id as usize] = e as u32;
        self.used[e] = round + 1;
        self.surfaces[e * self.n_cells..(e + 1) * self.n_cells].copy_from_slice(surface);
    }
}
