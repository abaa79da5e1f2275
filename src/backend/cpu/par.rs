//! Splitting row-major work over the current rayon pool.

use rayon::prelude::*;

use super::profile::busy;

/// Calls `f(first_row, rows)` on up to `threads` disjoint runs of whole rows of `data`.
pub fn par_chunks_mut<F>(data: &mut [f32], row_len: usize, threads: usize, f: F)
where
    F: Fn(usize, &mut [f32]) + Sync,
{
    let rows = if row_len == 0 { 0 } else { data.len() / row_len };
    // Small jobs are not worth the hand-off.
    if threads <= 1 || rows < 2 || data.len() < 1 << 14 {
        busy(|| f(0, data));
        return;
    }
    let per = rows.div_ceil(threads);
    data.par_chunks_mut(per * row_len).enumerate().for_each(|(i, chunk)| busy(|| f(i * per, chunk)));
}
