//! Earth Mover's Distance between two equal-size clouds by the auction algorithm.
//!
//! - [`emd`]`(a [B, n, 3], b [B, n, 3], params)`: the min-cost bijection per cloud pair by
//!   an epsilon-scaled Jacobi auction on the device ([`gpu`], kernel
//!   `shaders/emd_auction.wgsl`), and its cost `sum_i ||a_i - b_assign(i)||` as a `[B]`
//!   tensor differentiable with respect to both clouds (the assignment held fixed).
//! - [`emd_warm`]: the same started from the prices of an earlier call against the same
//!   targets (every call returns its final prices, O(n) per cloud).
//! - [`cpu`]: the auction's CPU reference; [`exact`]: the exact optimum (JV), for tests.
//!
//! Guarantees: the assignment is always a bijection (a final phase that hits
//! `max_rounds` is completed on the host as in [`cpu::auction_cpu`]); the same inputs give
//! the same assignment (integer atomics only); when the final phase converges the cost
//! is within `n * eps_final` of the optimum, cold or warm. Sizes: any `n >= 0`; `n = 0`
//! (or `B = 0`) gives a zero cost `[B]` and an empty assignment `[B, 0]`. Clouds of
//! different shapes are an error naming both. By default the eps values are relative to
//! each pair's mean nearest-neighbour distance, so the default's converged bound is 1% of
//! the optimum whatever the clouds' scale ([`AuctionParams`]; [`EmdStats::phase_eps`]
//! gives them in cloud units).
//!
//! The gradient of `||x - y||` is `(x - y) / ||x - y||`, taken as 0 where the points
//! coincide ([`crate::ops::loss::row_norm`]).
//!
//! Each call waits for the device a few times (it reads the per-cloud progress to know
//! when the auction is done) and once more, with a download of both clouds, when a
//! cloud needs the host completion. On lavapipe (a CPU; correctness platform) the GPU
//! assignment equals [`cpu::auction_cpu`]'s bit for bit; other devices may differ in
//! the last bit of `sqrt` and take an equally good path. Coordinates must be finite
//! (non-finite ones are reported as an error only when the host completion runs).

pub mod cpu;
pub mod exact;
pub mod gpu;

pub use cpu::AuctionParams;

use crate::error::Result;
use crate::ops::elementwise::sub;
use crate::ops::group::gather_points;
use crate::ops::loss::row_norm;
use crate::ops::reduce::sum_mid;
use crate::tensor::Tensor;

/// Output of [`emd`].
pub struct EmdOutput {
    /// f32 `[B]`: the matching's total Euclidean cost per cloud pair; differentiable
    /// with respect to both clouds.
    pub cost: Tensor,
    /// u32 `[B, n]`: `a[c, i]` is matched to `b[c, assign[c, i]]` (a bijection).
    pub assign: Tensor,
    /// f32 `[B, n]`: the auction's final prices of the targets `b`: a warm start
    /// ([`emd_warm`]) for later auctions against the same targets.
    pub prices: Tensor,
}

/// Host-side information about one [`emd_with_stats`] call.
#[derive(Debug, Clone, PartialEq)]
pub struct EmdStats {
    /// Auction rounds per cloud over all phases.
    pub rounds: Vec<u32>,
    /// Points per cloud the final phase left unassigned (completed on the host).
    pub repaired: Vec<u32>,
    /// Auction kernel dispatches the call recorded.
    pub dispatches: u32,
    /// Per cloud, the eps of each phase in cloud units; a converged cloud's cost is within
    /// `n * ` its last eps of the optimum.
    pub phase_eps: Vec<Vec<f32>>,
    /// Per cloud, rounds per phase.
    pub phase_rounds: Vec<Vec<u32>>,
    /// Per cloud, bids (scans of all targets) per phase.
    pub phase_bids: Vec<Vec<u32>>,
}

/// EMD of each cloud pair of `a`, `b` (`[B, n, 3]`, same shape): see the module doc.
pub fn emd(a: &Tensor, b: &Tensor, params: &AuctionParams) -> Result<EmdOutput> {
    Ok(emd_with_stats(a, b, params)?.0)
}

/// [`emd`] plus round and repair counts.
pub fn emd_with_stats(a: &Tensor, b: &Tensor, params: &AuctionParams) -> Result<(EmdOutput, EmdStats)> {
    emd_warm(a, b, params, None)
}

/// [`emd_with_stats`] started from the prices `warm` (f32 `[B, n]`, e.g. the
/// [`EmdOutput::prices`] of an earlier call against the same targets `b`): the auction
/// then runs the phases from `params.eps_warm` down (fewer bids when the prices still
/// fit: a cloud jittered by a tenth of the mean nearest distance takes a third of the cold
/// time in the bench). Same guarantees as a cold start (bijection, determinism, the
/// bound). Measured on autoencoder decodings one epoch apart (and on the sub-code
/// decodings from D(z)'s prices), the old prices cost 1.3-4x the bids of a cold start at
/// `eps_warm` <= 4 `eps_final` and about the same above, so training does not use them.
pub fn emd_warm(
    a: &Tensor,
    b: &Tensor,
    params: &AuctionParams,
    warm: Option<&Tensor>,
) -> Result<(EmdOutput, EmdStats)> {
    let (batch, n) = gpu::pair_dims(a, b)?;
    let run = crate::tensor::no_grad(|| gpu::auction_gpu_from(a, b, params, warm, &gpu::Launch::default()))?;
    let cost = matching_cost(a, b, &run.assign, batch, n)?;
    Ok((EmdOutput { cost, assign: run.assign, prices: run.prices }, run.stats))
}

/// `sum_i ||a[c, i] - b[c, assign[c, i]]||` per cloud, `[B]`, differentiable in `a` and
/// `b` through the fixed assignment: gather, subtract, row norm, sum per cloud.
pub fn matching_cost(a: &Tensor, b: &Tensor, assign: &Tensor, batch: usize, n: usize) -> Result<Tensor> {
    if batch == 0 || n == 0 {
        return Tensor::zeros(&[batch]);
    }
    let matched = gather_points(b, assign)?; // [B, n, 3]
    let diff = sub(a, &matched)?.reshape(&[batch * n, 3])?;
    let norms = row_norm(&diff)?; // [B * n]
    sum_mid(&norms, batch, n, 1)?.reshape(&[batch])
}

/// The CPU reference on the same inputs: [`cpu::auction_cpu`] per cloud pair (reads the
/// tensors back; for tests and benchmarks).
pub fn emd_cpu(a: &Tensor, b: &Tensor, params: &AuctionParams) -> Result<Vec<cpu::AuctionResult>> {
    emd_cpu_from(a, b, params, None)
}

/// [`emd_cpu`] with warm prices `[B, n]` (as [`emd_warm`]).
pub fn emd_cpu_from(
    a: &Tensor,
    b: &Tensor,
    params: &AuctionParams,
    warm: Option<&Tensor>,
) -> Result<Vec<cpu::AuctionResult>> {
    let (batch, n) = gpu::pair_dims(a, b)?;
    gpu::check_params(params)?;
    let (av, bv) = (a.to_vec_f32()?, b.to_vec_f32()?);
    let wv = match warm {
        Some(w) => Some(w.to_vec_f32()?),
        None => None,
    };
    let pts = |v: &[f32], c: usize| -> Vec<[f32; 3]> {
        v[c * n * 3..(c + 1) * n * 3].chunks_exact(3).map(|p| [p[0], p[1], p[2]]).collect()
    };
    Ok((0..batch)
        .map(|c| {
            let w = wv.as_ref().map(|w| &w[c * n..(c + 1) * n]);
            cpu::auction_cpu_from(&pts(&av, c), &pts(&bv, c), *params, w).0
        })
        .collect())
}
