//! Exact assignment (Jonker-Volgenant).
//!
//! [`exact_assignment`] solves the linear sum assignment problem between two equal-size
//! point clouds with cost `||a_i - b_j||` (Euclidean, computed in f64 from the f32
//! coordinates): it returns the optimal bijection `a[i] -> b[assign[i]]` and its total
//! cost. This is the ground truth the auction (CPU reference and GPU kernels) is checked
//! against; it is not meant for training.
//!
//! Algorithm: Jonker-Volgenant column reduction as the initial partial assignment, then
//! one shortest augmenting path (Dijkstra on reduced costs, as in Crouse 2016 and scipy's
//! `linear_sum_assignment`) per unassigned row. O(n^3) worst case, far less on point
//! clouds. Up to [`DENSE_MAX`] points the n x n f64 cost matrix is stored (128 MB at
//! 4096); above that each scanned row is recomputed on the fly (O(n) memory).
//!
//! Inputs must be finite; `a` and `b` must have the same length.

/// Largest n for which the full f64 cost matrix is stored.
pub const DENSE_MAX: usize = 4096;

const NONE: usize = usize::MAX;

#[inline(always)]
fn dist_f64(p: &[f32; 3], q: &[f32; 3]) -> f64 {
    let dx = p[0] as f64 - q[0] as f64;
    let dy = p[1] as f64 - q[1] as f64;
    let dz = p[2] as f64 - q[2] as f64;
    (dx * dx + dy * dy + dz * dz).sqrt()
}

/// Access to the cost matrix `c[i][j] = ||a_i - b_j||`.
trait CostRows {
    fn cost(&self, i: usize, j: usize) -> f64;
}

struct Dense {
    n: usize,
    c: Vec<f64>,
}

impl Dense {
    fn new(a: &[[f32; 3]], b: &[[f32; 3]]) -> Self {
        let n = a.len();
        let mut c = Vec::with_capacity(n * n);
        for p in a {
            c.extend(b.iter().map(|q| dist_f64(p, q)));
        }
        Dense { n, c }
    }
}

impl CostRows for Dense {
    #[inline(always)]
    fn cost(&self, i: usize, j: usize) -> f64 {
        self.c[i * self.n + j]
    }
}

/// Costs computed when scanned (only the columns still unsettled are computed).
struct OnTheFly<'a> {
    a: &'a [[f32; 3]],
    b: &'a [[f32; 3]],
}

impl CostRows for OnTheFly<'_> {
    #[inline(always)]
    fn cost(&self, i: usize, j: usize) -> f64 {
        dist_f64(&self.a[i], &self.b[j])
    }
}

/// Optimal bijection minimising `sum_i ||a[i] - b[assign[i]]||`, and that total (f64).
///
/// Handles n = 0 (empty, cost 0), n = 1 and duplicated points. Panics if the lengths
/// differ.
pub fn exact_assignment(a: &[[f32; 3]], b: &[[f32; 3]]) -> (Vec<usize>, f64) {
    assert_eq!(a.len(), b.len(), "exact_assignment: clouds must have equal size");
    let n = a.len();
    if n == 0 {
        return (Vec::new(), 0.0);
    }
    let assign = if n <= DENSE_MAX { solve(n, Dense::new(a, b)) } else { solve(n, OnTheFly { a, b }) };
    let cost = assign.iter().enumerate().map(|(i, &j)| dist_f64(&a[i], &b[j])).sum();
    (assign, cost)
}

/// Shortest augmenting path solver. Invariants: reduced costs `c[i][j] - u[i] - v[j]`
/// are >= 0 everywhere and 0 on assigned pairs.
fn solve<C: CostRows>(n: usize, c: C) -> Vec<usize> {
    let inf = f64::INFINITY;
    let mut u = vec![0.0f64; n];
    let mut v = vec![inf; n];
    let mut col4row = vec![NONE; n];
    let mut row4col = vec![NONE; n];

    // Column reduction: v[j] = min_i c[i][j]; assign column j to its argmin row when that
    // row is still free (u = 0 keeps every reduced cost >= 0, assigned pairs tight).
    let mut argmin = vec![0usize; n];
    for i in 0..n {
        for j in 0..n {
            let cij = c.cost(i, j);
            if cij < v[j] {
                v[j] = cij;
                argmin[j] = i;
            }
        }
    }
    for j in (0..n).rev() {
        let i = argmin[j];
        if col4row[i] == NONE {
            col4row[i] = j;
            row4col[j] = i;
        }
    }

    augment_rows(n, &c, &mut u, &mut v, &mut col4row, &mut row4col);
    col4row
}

/// Augments every free row by a shortest path in reduced costs `c - u - v`. Keeps the
/// assignment a bijection whatever the duals; optimal when reduced costs are >= 0 and 0 on
/// the assigned pairs on entry.
fn augment_rows<C: CostRows>(
    n: usize,
    c: &C,
    u: &mut [f64],
    v: &mut [f64],
    col4row: &mut [usize],
    row4col: &mut [usize],
) {
    let inf = f64::INFINITY;
    let mut spc = vec![inf; n]; // shortest path cost to each column
    let mut path = vec![NONE; n]; // predecessor row of each column
    let mut remaining: Vec<usize> = Vec::with_capacity(n);
    let mut sr: Vec<usize> = Vec::with_capacity(n); // rows in the tree
    let mut sc: Vec<usize> = Vec::with_capacity(n); // columns scanned (settled)

    for cur in 0..n {
        if col4row[cur] != NONE {
            continue;
        }
        remaining.clear();
        remaining.extend((0..n).rev());
        spc.fill(inf);
        sr.clear();
        sc.clear();

        let mut min_val = 0.0f64;
        let mut i = cur;
        let sink;
        loop {
            sr.push(i);
            let base = min_val - u[i];
            let mut lowest = inf;
            let mut index = NONE;
            for (it, &j) in remaining.iter().enumerate() {
                let r = base + c.cost(i, j) - v[j];
                let mut s = spc[j];
                if r < s {
                    path[j] = i;
                    spc[j] = r;
                    s = r;
                }
                if s < lowest || (s == lowest && row4col[j] == NONE) {
                    lowest = s;
                    index = it;
                }
            }
            assert!(index != NONE, "exact_assignment: non-finite costs");
            min_val = lowest;
            let j = remaining.swap_remove(index);
            sc.push(j);
            if row4col[j] == NONE {
                sink = j;
                break;
            }
            i = row4col[j];
        }

        // Dual update.
        u[cur] += min_val;
        for &r in &sr[1..] {
            u[r] += min_val - spc[col4row[r]];
        }
        for &j in &sc {
            v[j] -= min_val - spc[j];
        }

        // Augment along the path back to `cur`.
        let mut j = sink;
        loop {
            let r = path[j];
            row4col[j] = r;
            let prev = col4row[r];
            col4row[r] = j;
            if r == cur {
                break;
            }
            j = prev;
        }
    }
}

/// Completes a partial assignment (`a2b[i] = j` or `u32::MAX` for free; injective) into
/// a bijection by one shortest augmenting path per free `a_i`, using `price` (the auction's
/// prices, duals `v_j = -price_j`) as the starting duals, matched pairs made tight. With
/// eps-optimal prices (an auction cut short) the result is within about the auction's
/// bound; in every case it is a bijection that keeps the given pairs unless an augmenting
/// path reroutes them. Rows are computed on the fly (O(n) memory). Returns the number of
/// points that were free. The f64 search of the exact solver.
pub fn complete_assignment_f64(a: &[[f32; 3]], b: &[[f32; 3]], a2b: &mut [u32], price: &[f32]) -> usize {
    let n = a.len();
    assert!(b.len() == n && a2b.len() == n && price.len() == n);
    let mut col4row = vec![NONE; n];
    let mut row4col = vec![NONE; n];
    for (i, &j) in a2b.iter().enumerate() {
        if j != u32::MAX {
            let j = j as usize;
            assert!(j < n && row4col[j] == NONE, "complete_assignment: not injective");
            col4row[i] = j;
            row4col[j] = i;
        }
    }
    let free = col4row.iter().filter(|&&j| j == NONE).count();
    if free == 0 {
        return 0;
    }
    let v0: Vec<f64> = price.iter().map(|&p| -(p as f64)).collect();
    let mut v = v0;
    let mut u: Vec<f64> = (0..n)
        .map(|i| match col4row[i] {
            NONE => 0.0,
            j => dist_f64(&a[i], &b[j]) - v[j],
        })
        .collect();
    let c = OnTheFly { a, b };
    augment_rows(n, &c, &mut u, &mut v, &mut col4row, &mut row4col);
    for (o, &j) in a2b.iter_mut().zip(&col4row) {
        *o = j as u32;
    }
    free
}

/// Clouds from this many points on are completed by [`complete_assignment_f32`]; smaller
/// ones by [`complete_assignment_f64`].
pub const F32_COMPLETION_MIN: usize = 1024;

/// Completes a partial assignment into a bijection (the auction's host completion): see
/// [`complete_assignment_f32`] and [`complete_assignment_f64`], which differ only in
/// precision and speed. The f32 search from [`F32_COMPLETION_MIN`] points on, where the
/// completion costs milliseconds per leftover (n = 2048: 7-14 ms in f64, half in f32);
/// below it the f64 search costs well under a millisecond and keeps the small presets'
/// training (256 points) bit for bit as it was validated.
pub fn complete_assignment(a: &[[f32; 3]], b: &[[f32; 3]], a2b: &mut [u32], price: &[f32]) -> usize {
    if a.len() >= F32_COMPLETION_MIN {
        complete_assignment_f32(a, b, a2b, price)
    } else {
        complete_assignment_f64(a, b, a2b, price)
    }
}

/// Completes a partial assignment (`a2b[i] = j` or `u32::MAX` for free; injective) into
/// a bijection by one shortest augmenting path per free `a_i` (in increasing i), using
/// `price` (the auction's prices, duals `v_j = -price_j`) as the starting duals, matched
/// pairs made tight. With eps-optimal prices (an auction cut short) the result is within
/// about the auction's bound; in every case it is a bijection that keeps the given pairs
/// unless an augmenting path reroutes them. O(n) memory. Returns the number of points
/// that were free.
///
/// Each search from a free point settles most of the cloud before it reaches a free
/// target (the auction leaves nearly every pair tight, and the free targets are the ones
/// nobody wanted), so the cost is about n row scans per free point. The scans are in f32
/// over the targets by axis, loops the compiler vectorizes (16 lanes wide where the CPU
/// has AVX-512F, 8 with AVX2, chosen at run time), and the settled targets hold NaN rather than being
/// removed: about 3x faster than [`complete_assignment_f64`] (bench `--only emd`), with
/// the same gaps. Ties between equal path costs go to a free target, then to the lowest
/// index: deterministic, and the same on every CPU.
pub fn complete_assignment_f32(a: &[[f32; 3]], b: &[[f32; 3]], a2b: &mut [u32], price: &[f32]) -> usize {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx512f") {
        // SAFETY: the CPU has AVX-512F (checked just above).
        return unsafe { complete_f32_avx512(a, b, a2b, price) };
    }
    complete_assignment_f32_avx2(a, b, a2b, price)
}

/// [`complete_assignment_f32`]'s AVX2 build where the CPU has AVX2, else the baseline
/// (what [`complete_assignment_f32`] runs without AVX-512F; the test compares it too).
#[doc(hidden)]
pub fn complete_assignment_f32_avx2(a: &[[f32; 3]], b: &[[f32; 3]], a2b: &mut [u32], price: &[f32]) -> usize {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2 (checked just above).
        return unsafe { complete_f32_avx2(a, b, a2b, price) };
    }
    complete_f32(a, b, a2b, price)
}

/// [`complete_assignment_f32`] without the AVX2 build (for the test that both agree).
#[doc(hidden)]
pub fn complete_assignment_f32_baseline(a: &[[f32; 3]], b: &[[f32; 3]], a2b: &mut [u32], price: &[f32]) -> usize {
    complete_f32(a, b, a2b, price)
}

/// [`complete_f32`] compiled for AVX2: its scans are then 8 lanes wide instead of SSE2's
/// 4 (the same arithmetic: Rust never contracts into fma, and sqrt is exact in both).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn complete_f32_avx2(a: &[[f32; 3]], b: &[[f32; 3]], a2b: &mut [u32], price: &[f32]) -> usize {
    complete_f32(a, b, a2b, price)
}

/// [`complete_f32`] compiled for AVX-512F: 16 lanes a vector where the CPU has it.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn complete_f32_avx512(a: &[[f32; 3]], b: &[[f32; 3]], a2b: &mut [u32], price: &[f32]) -> usize {
    complete_f32(a, b, a2b, price)
}

/// Lanes of the lowest-cost reduction in [`complete_f32`].
const LANES: usize = 8;

#[inline(always)]
fn complete_f32(a: &[[f32; 3]], b: &[[f32; 3]], a2b: &mut [u32], price: &[f32]) -> usize {
    let n = a.len();
    assert!(b.len() == n && a2b.len() == n && price.len() == n);
    const FREE: u32 = u32::MAX;
    let mut row4col = vec![FREE; n];
    for (i, &j) in a2b.iter().enumerate() {
        if j != FREE {
            let j = j as usize;
            assert!(j < n && row4col[j] == FREE, "complete_assignment: not injective");
            row4col[j] = i as u32;
        }
    }
    let free: Vec<usize> = (0..n).filter(|&i| a2b[i] == FREE).collect();
    if free.is_empty() {
        return 0;
    }
    let (bx, by, bz): (Vec<f32>, Vec<f32>, Vec<f32>) =
        (b.iter().map(|q| q[0]).collect(), b.iter().map(|q| q[1]).collect(), b.iter().map(|q| q[2]).collect());
    let d = |i: usize, j: usize| {
        let (dx, dy, dz) = (a[i][0] - bx[j], a[i][1] - by[j], a[i][2] - bz[j]);
        (dx * dx + dy * dy + dz * dz).sqrt()
    };
    let mut v: Vec<f32> = price.iter().map(|&p| -p).collect();
    let mut u: Vec<f32> =
        (0..n).map(|i| if a2b[i] == FREE { 0.0 } else { d(i, a2b[i] as usize) - v[a2b[i] as usize] }).collect();
    let inf = f32::INFINITY;
    let mut spc = vec![inf; n]; // shortest path cost to each target; NaN once settled
    let mut path = vec![0u32; n]; // predecessor row of each target
    let mut rows: Vec<usize> = Vec::new();
    let mut cols: Vec<usize> = Vec::new(); // settled targets
    let mut settled: Vec<f32> = Vec::new(); // and their path costs
    let tail = n - n % LANES;
    for &cur in &free {
        spc.fill(inf);
        rows.clear();
        cols.clear();
        settled.clear();
        let mut min_val = 0.0f32;
        let mut i = cur;
        let sink = loop {
            rows.push(i);
            let base = min_val - u[i];
            let (px, py, pz) = (a[i][0], a[i][1], a[i][2]);
            let row = i as u32;
            // Settled targets hold NaN, which no comparison below takes.
            for ((((s, p), &x), &y), (&z, &vj)) in
                spc.iter_mut().zip(path.iter_mut()).zip(&bx).zip(&by).zip(bz.iter().zip(&v))
            {
                let (dx, dy, dz) = (px - x, py - y, pz - z);
                let r = base + (dx * dx + dy * dy + dz * dz).sqrt() - vj;
                let better = r < *s;
                *s = if better { r } else { *s };
                *p = if better { row } else { *p };
            }
            // The lowest open cost, in LANES running minima (a loop the compiler vectorizes).
            let mut acc = [inf; LANES];
            for s8 in spc.chunks_exact(LANES) {
                for k in 0..LANES {
                    acc[k] = if s8[k] < acc[k] { s8[k] } else { acc[k] };
                }
            }
            let mut lowest = spc[tail..].iter().fold(inf, |m, &s| if s < m { s } else { m });
            for &x in &acc {
                lowest = if x < lowest { x } else { lowest };
            }
            assert!(lowest < inf, "complete_assignment: non-finite costs");
            // Its target: the first free one of that cost, else the first one.
            let mut index = usize::MAX;
            for (c, s8) in spc.chunks(LANES).enumerate() {
                let mut hit = false;
                for &s in s8 {
                    hit |= s == lowest;
                }
                if !hit {
                    continue;
                }
                for (k, &s) in s8.iter().enumerate() {
                    let j = c * LANES + k;
                    if s == lowest {
                        if row4col[j] == FREE {
                            index = j;
                            break;
                        }
                        if index == usize::MAX {
                            index = j;
                        }
                    }
                }
                if row4col[index] == FREE {
                    break;
                }
            }
            min_val = lowest;
            spc[index] = f32::NAN;
            cols.push(index);
            settled.push(lowest);
            if row4col[index] == FREE {
                break index;
            }
            i = row4col[index] as usize;
        };
        for (&j, &c) in cols.iter().zip(&settled) {
            spc[j] = c;
        }
        // Dual update, then the augmentation back to `cur`.
        u[cur] += min_val;
        for &r in &rows[1..] {
            u[r] += min_val - spc[a2b[r] as usize];
        }
        for &j in &cols {
            v[j] -= min_val - spc[j];
        }
        let mut j = sink;
        loop {
            let r = path[j] as usize;
            row4col[j] = r as u32;
            let prev = a2b[r];
            a2b[r] = j as u32;
            if r == cur {
                break;
            }
            j = prev as usize;
        }
    }
    free.len()
}
