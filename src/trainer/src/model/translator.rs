//! Stage 2: latent translators trained as WGANs with gradient penalty, feature
//! preservation and cycle losses (Yin et al., "LOGAN", TOG 2019, section 4).
//!
//! For T_XY (swap X and Y for T_YX):
//! - critic loss:  E[F_Y(T_XY(x))] - E[F_Y(y)] + lambda_2 * GP,
//!   GP = mean((||d F_Y(xhat) / d xhat||_2 - 1)^2), xhat = y + a (T_XY(x) - y), a ~ U(0, 1);
//! - translator loss: -E[F_Y(T_XY(x))] + alpha * mean|y - T_XY(y)|
//!   + beta * (mean|T_YX(T_XY(x)) - x| + mean|T_XY(T_YX(y)) - y|).

use super::{BnLayer, Norm};
use crate::config::TranslatorConfig;
use logan_engine::nn::{Linear, Param};
use logan_engine::ops;
use logan_engine::{Result, Tensor};

/// An MLP of BN + ReLU (+ dropout) hidden layers and a linear output.
pub struct Mlp {
    pub hidden: Vec<BnLayer>,
    pub out: Linear,
    pub dropout: f32,
}

impl Mlp {
    pub fn new(
        name: &str,
        input: usize,
        hidden: &[usize],
        output: usize,
        dropout: f32,
        rng: &mut impl rand::Rng,
    ) -> Result<Mlp> {
        let mut layers = Vec::new();
        let mut w = input;
        for (i, &h) in hidden.iter().enumerate() {
            layers.push(BnLayer::new(&format!("{name}.{i}"), w, h, rng)?);
            w = h;
        }
        Ok(Mlp { hidden: layers, out: Linear::new(&format!("{name}.out"), w, output, rng)?, dropout })
    }

    /// `seed` picks the dropout masks of this call (training only). Training normalises
    /// each batch by its own statistics and leaves the stored ones alone: a translator
    /// sees batches of both domains (its source for the adversarial and cycle terms, its
    /// target for feature preservation), so running averages would mix them. Inference
    /// uses the statistics [`Mlp::calibrate`] stored, so rows are independent.
    pub fn forward(&self, x: &Tensor, training: bool, seed: u32) -> Result<Tensor> {
        let norm = if training { Norm::Batch { update: false } } else { Norm::Running };
        let mut h = x.clone();
        for (i, l) in self.hidden.iter().enumerate() {
            h = l.forward_with(&h, norm, Some((self.dropout, seed.wrapping_mul(31).wrapping_add(i as u32))))?;
        }
        self.out.forward(&h, false)
    }

    /// Stores in every batch-norm layer the population statistics (mean, biased variance)
    /// of `x` `[rows, input]` passed through the layers below it without dropout. Called
    /// with a translator's whole source-domain training set, this makes inference
    /// normalise a code the same way whether it is translated alone or in a folder.
    pub fn calibrate(&self, x: &Tensor) -> Result<()> {
        logan_engine::no_grad(|| {
            let mut h = x.clone();
            for l in &self.hidden {
                let z = l.fc.forward(&h, false)?;
                l.bn.set_statistics(&z)?;
                h = ops::relu(&l.bn.forward(&z, false)?)?;
            }
            Ok(())
        })
    }

    pub fn params(&self) -> Vec<Param> {
        let mut p: Vec<Param> = self.hidden.iter().flat_map(|l| l.params()).collect();
        p.extend(self.out.params());
        p
    }

    pub fn buffers(&self) -> Vec<Param> {
        self.hidden.iter().flat_map(|l| l.buffers()).collect()
    }
}

/// T_XY or T_YX: a code of one domain to a code of the other.
pub type Translator = Mlp;
/// F_X or F_Y: a WGAN critic (no sigmoid).
pub type Critic = Mlp;

/// Both translators and both critics.
pub struct LatentGan {
    pub cfg: TranslatorConfig,
    pub t_ab: Translator,
    pub t_ba: Translator,
    pub f_a: Critic,
    pub f_b: Critic,
}

impl LatentGan {
    pub fn new(cfg: &TranslatorConfig) -> Result<LatentGan> {
        let mut rng = logan_engine::nn::init_rng(cfg.seed);
        let d = cfg.code_dim;
        Ok(LatentGan {
            cfg: cfg.clone(),
            t_ab: Mlp::new("t_ab", d, &cfg.translator_hidden, d, cfg.dropout, &mut rng)?,
            t_ba: Mlp::new("t_ba", d, &cfg.translator_hidden, d, cfg.dropout, &mut rng)?,
            f_a: Mlp::new("f_a", d, &cfg.critic_hidden, 1, cfg.dropout, &mut rng)?,
            f_b: Mlp::new("f_b", d, &cfg.critic_hidden, 1, cfg.dropout, &mut rng)?,
        })
    }

    pub fn translator_params(&self) -> Vec<Param> {
        let mut p = self.t_ab.params();
        p.extend(self.t_ba.params());
        p
    }
}

/// The WGAN-GP gradient penalty of `critic` at `xhat` `[B, d]`:
/// mean over rows of (||d sum F(xhat) / d xhat_row|| - 1)^2. The input gradient is
/// taken with `create_graph`, so the penalty is differentiable in the critic's weights.
pub fn gradient_penalty(critic: &Critic, xhat: &Tensor, seed: u32) -> Result<Tensor> {
    let xhat = xhat.detach();
    // A leaf that requires grad, so the critic's output depends on it on the tape.
    let x = xhat.leaf();
    let out = critic.forward(&x, true, seed)?;
    let total = ops::sum_all(&out)?;
    let g = logan_engine::autograd::grad(&total, &[&x], true)?.remove(0);
    ops::norm_penalty(&g)
}

/// xhat = y + a (fake - y) with one a ~ U(0, 1) per row.
pub fn interpolate(real: &Tensor, fake: &Tensor, a: &[f32]) -> Result<Tensor> {
    let at = Tensor::from_f32(a, &[a.len()])?;
    ops::lerp_rows(real, fake, &at)
}

/// Critic loss for one direction: E[F(fake)] - E[F(real)] + lambda_2 GP, and the
/// Wasserstein estimate E[F(real)] - E[F(fake)].
pub fn critic_loss(
    critic: &Critic,
    real: &Tensor,
    fake: &Tensor,
    a: &[f32],
    lambda2: f32,
    seed: u32,
) -> Result<(Tensor, Tensor)> {
    let f_real = ops::mean_all(&critic.forward(real, true, seed)?)?;
    let f_fake = ops::mean_all(&critic.forward(&fake.detach(), true, seed.wrapping_add(1))?)?;
    let gp = gradient_penalty(critic, &interpolate(real, &fake.detach(), a)?, seed.wrapping_add(2))?;
    let wdist = ops::sub(&f_real, &f_fake)?;
    let loss = ops::add(&ops::scale(&wdist, -1.0)?, &ops::scale(&gp, lambda2)?)?;
    Ok((loss, wdist))
}

/// Feature preservation: mean |y - T(y)|, a code already in T's target domain should stay.
pub fn feature_preservation(t: &Translator, y: &Tensor, seed: u32) -> Result<Tensor> {
    ops::l1_loss(&t.forward(y, true, seed)?, y)
}

/// Cycle: mean |T_back(T_fwd(x)) - x|.
pub fn cycle(t_fwd: &Translator, t_back: &Translator, x: &Tensor, seed: u32) -> Result<Tensor> {
    let there = t_fwd.forward(x, true, seed)?;
    ops::l1_loss(&t_back.forward(&there, true, seed.wrapping_add(7))?, x)
}
