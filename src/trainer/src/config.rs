//! Every setting of the model and its training, with the paper's values as defaults
//! (Yin et al., "LOGAN", TOG 2019: the README names it). One type per stage; each is saved inside its checkpoints, so a
//! checkpoint of a different configuration is refused with the differing fields named.

use serde::{Deserialize, Serialize};

/// One PointNet++ set-abstraction layer.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SaConfig {
    pub npoint: usize,
    pub radius: f32,
    pub nsample: usize,
    pub mlp: Vec<usize>,
    /// Widths of the branch head after this layer (batch norm + ReLU on each).
    pub head: Vec<usize>,
}

/// The multi-scale overcomplete autoencoder.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AeConfig {
    pub points: usize,
    pub sa: Vec<SaConfig>,
    /// Hidden widths of the decoder; its output is `points * 3`.
    pub decoder: Vec<usize>,
    /// Weight of the four sub-code reconstructions (lambda_1).
    pub lambda1: f32,
}

impl Default for AeConfig {
    fn default() -> Self {
        let sa = |npoint, radius, mlp: [usize; 3], head: [usize; 3]| SaConfig {
            npoint,
            radius,
            nsample: 64,
            mlp: mlp.to_vec(),
            head: head.to_vec(),
        };
        AeConfig {
            points: 2048,
            sa: vec![
                sa(512, 0.1, [64, 64, 128], [128, 128, 64]),
                sa(256, 0.2, [128, 128, 256], [256, 256, 64]),
                sa(128, 0.3, [256, 256, 256], [256, 256, 64]),
                sa(32, 0.4, [256, 256, 256], [256, 256, 64]),
            ],
            decoder: vec![256, 512, 1024],
            lambda1: 0.1,
        }
    }
}

impl AeConfig {
    /// Divides the decoder's hidden widths by `div` (at least 32 each); 1 keeps the paper's.
    pub fn with_decoder_div(mut self, div: usize) -> AeConfig {
        let paper = AeConfig::default().decoder;
        self.decoder = paper.iter().map(|w| (w / div.max(1)).max(32)).collect();
        self
    }

    /// The code width: the sum of the branch heads' last widths (256 by default).
    pub fn code_dim(&self) -> usize {
        self.sa.iter().map(|s| *s.head.last().unwrap_or(&0)).sum()
    }

    /// A reduced model for CPU drivers: fewer points, centroids and neighbours, narrower
    /// layers, the same structure. `width_div` divides every width (1 = the paper's).
    pub fn small(points: usize, width_div: usize) -> AeConfig {
        let mut c = AeConfig::default();
        let f = points as f32 / 2048.0;
        c.points = points;
        for s in &mut c.sa {
            s.npoint = ((s.npoint as f32 * f).round() as usize).max(4);
            s.nsample = 16;
            s.mlp.iter_mut().for_each(|w| *w = (*w / width_div).max(8));
            let last = s.head.len() - 1;
            for (i, w) in s.head.iter_mut().enumerate() {
                if i != last {
                    *w = (*w / width_div).max(8);
                }
            }
        }
        c.decoder.iter_mut().for_each(|w| *w = (*w / width_div).max(32));
        c
    }

    /// Checks the settings make a network, with a message naming the bad one.
    pub fn validate(&self) -> Result<(), String> {
        if self.points == 0 {
            return Err("points must be positive".into());
        }
        let mut prev = self.points;
        for (i, s) in self.sa.iter().enumerate() {
            if s.npoint == 0 || s.npoint > prev {
                return Err(format!("SA{} npoint {} must be in 1..={prev}", i + 1, s.npoint));
            }
            if s.nsample == 0 || s.mlp.is_empty() || s.head.is_empty() || s.radius <= 0.0 {
                return Err(format!("SA{} needs nsample, radius, mlp and head", i + 1));
            }
            prev = s.npoint;
        }
        Ok(())
    }
}

/// Settings of autoencoder training.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AeTrainConfig {
    pub epochs: usize,
    pub batch: usize,
    pub lr: f32,
    pub seed: u64,
    pub checkpoint_every: usize,
    /// Auction EMD during training: the final epsilon, relative to each pair's mean
    /// nearest-neighbour distance (a bound of that fraction of the optimum), and the round
    /// cap per phase (a capped last phase is completed on the host by shortest augmenting
    /// paths).
    pub emd_eps: f32,
    pub emd_rounds: u32,
    /// Weight of an added Chamfer term, per decoding: `chamfer_weight * n * Chamfer`
    /// (the summed squared nearest-neighbour distances) beside its EMD; 0 (the paper's)
    /// leaves EMD alone. At 1 a point 1/2 unit off the shape feels the EMD's pull again;
    /// at 10, one 0.05 off: it pulls stray points onto strokes, which EMD alone does slowly.
    #[serde(default)]
    pub chamfer_weight: f32,
    /// Cosine decay of the learning rate from `lr` to this over all steps of `epochs`;
    /// `None`: constant (the paper's). Short runs end nearer a minimum with it.
    #[serde(default)]
    pub lr_final: Option<f32>,
}

impl AeTrainConfig {
    /// The learning rate of step `step` of `total`.
    pub fn lr_at(&self, step: usize, total: usize) -> f32 {
        match self.lr_final {
            Some(end) if total > 1 => {
                let t = step.min(total - 1) as f64 / (total - 1) as f64;
                (end as f64 + (self.lr - end) as f64 * 0.5 * (1.0 + (std::f64::consts::PI * t).cos())) as f32
            }
            _ => self.lr,
        }
    }
}

impl Default for AeTrainConfig {
    fn default() -> Self {
        AeTrainConfig {
            epochs: 400,
            batch: 32,
            lr: 5e-4,
            seed: 1,
            checkpoint_every: 10,
            emd_eps: 0.1,
            emd_rounds: 100,
            chamfer_weight: 0.0,
            lr_final: None,
        }
    }
}

/// The latent translators and critics, and their training.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TranslatorConfig {
    pub code_dim: usize,
    /// Hidden widths of a translator (4 x 256 in the paper), then a linear layer to `code_dim`.
    pub translator_hidden: Vec<usize>,
    /// Hidden widths of a critic (3 x 256), then a linear layer to 1.
    pub critic_hidden: Vec<usize>,
    pub dropout: f32,
    /// Gradient-penalty weight lambda_2.
    pub lambda2: f32,
    /// Feature-preservation weight alpha.
    pub alpha: f32,
    /// Cycle weight beta.
    pub beta: f32,
    pub feature_loss: bool,
    pub cycle_loss: bool,
    pub epochs: usize,
    pub batch: usize,
    pub lr: f32,
    pub lr_min: f32,
    pub lr_halve_every: usize,
    pub beta1: f32,
    pub critic_steps: usize,
    pub seed: u64,
    pub checkpoint_every: usize,
    /// Iterations per epoch; `None`: the paper's count from the data size (which is 1 for
    /// a few hundred codes, so small sets give it explicitly and keep the epoch schedule).
    #[serde(default)]
    pub iterations_per_epoch: Option<usize>,
}

impl Default for TranslatorConfig {
    fn default() -> Self {
        TranslatorConfig {
            code_dim: 256,
            translator_hidden: vec![256; 4],
            critic_hidden: vec![256; 3],
            dropout: 0.1,
            lambda2: 10.0,
            alpha: 20.0,
            beta: 20.0,
            feature_loss: true,
            cycle_loss: true,
            epochs: 600,
            batch: 128,
            lr: 0.002,
            lr_min: 5e-4,
            lr_halve_every: 100,
            beta1: 0.5,
            critic_steps: 2,
            seed: 1,
            checkpoint_every: 50,
            iterations_per_epoch: None,
        }
    }
}

impl TranslatorConfig {
    /// lr = lr0 * 0.5^floor(epoch / halve_every), floored at lr_min.
    pub fn lr_at(&self, epoch: usize) -> f32 {
        let halvings = (epoch / self.lr_halve_every.max(1)) as i32;
        (self.lr * 0.5f32.powi(halvings)).max(self.lr_min)
    }

    /// The configured count, else the paper's floor(floor(min(|X|, |Y|) / batch) / 2);
    /// at least 1.
    pub fn iterations_per_epoch(&self, nx: usize, ny: usize) -> usize {
        self.iterations_per_epoch.unwrap_or((nx.min(ny) / self.batch.max(1)) / 2).max(1)
    }
}

/// Names the top-level fields whose values differ between two serialisable configs.
pub fn diff_configs<T: Serialize>(a: &T, b: &T) -> Vec<String> {
    let (va, vb) = (serde_json::to_value(a).unwrap_or_default(), serde_json::to_value(b).unwrap_or_default());
    let mut out = Vec::new();
    if let (Some(ma), Some(mb)) = (va.as_object(), vb.as_object()) {
        for (k, x) in ma {
            match mb.get(k) {
                Some(y) if y == x => {}
                Some(y) => out.push(format!("{k}: {x} vs {y}")),
                None => out.push(format!("{k}: missing")),
            }
        }
    } else if va != vb {
        out.push(format!("{va} vs {vb}"));
    }
    out
}

/// The upsampling layer (one FC layer from the decoder's last hidden layer to
/// `points * m * 3`, sigmoid, scaled to `[-bound, bound]`) and its training.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct UpsamplerConfig {
    /// Displacement vectors per decoded point: n points become `n * m` (8: 2,048 -> 16,384).
    pub m: usize,
    /// Largest displacement per coordinate (0.05).
    pub bound: f32,
    pub epochs: usize,
    pub batch: usize,
    pub lr: f32,
    /// Points drawn at random from each cloud (prediction and ground truth) for the EMD
    /// loss; all of them when a cloud has fewer.
    pub sample_points: usize,
    pub seed: u64,
    pub checkpoint_every: usize,
    /// Auction EMD: final epsilon and round cap during training.
    pub emd_eps: f32,
    pub emd_rounds: u32,
}

impl Default for UpsamplerConfig {
    fn default() -> Self {
        UpsamplerConfig {
            m: 8,
            bound: 0.05,
            epochs: 80,
            batch: 32,
            lr: 5e-4,
            sample_points: 4096,
            seed: 1,
            checkpoint_every: 10,
            emd_eps: 0.005,
            emd_rounds: 2000,
        }
    }
}

/// The named starting points of `train` (`--preset`); each owns every default it changes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Preset {
    /// The paper's network and schedule: 2,048 points, its widths, 400 + 600 epochs.
    Paper,
    /// The README's main job: about ten minutes on lavapipe on 2 cores, train to eval.
    Small,
    /// About an hour on lavapipe on 2 cores: the same network as `small`, trained longer.
    Long,
}

impl Preset {
    /// The autoencoder; `points` overrides the preset's point count.
    pub fn autoencoder(self, points: Option<usize>) -> AeConfig {
        match self {
            Preset::Paper => AeConfig { points: points.unwrap_or(2048), ..AeConfig::default() },
            // Half-width encoder, the paper's decoder: on lavapipe the step is bound by its
            // dispatches more than by arithmetic, and at 8 epochs these widths took the
            // reconstruction's IOU against its own glyph from 0.49 (quarter widths) to 0.57.
            Preset::Small | Preset::Long => AeConfig::small(points.unwrap_or(256), 2).with_decoder_div(1),
        }
    }

    pub fn ae_training(self) -> AeTrainConfig {
        let paper = AeTrainConfig::default();
        match self {
            Preset::Paper => paper,
            // Batch 16: twice the updates an epoch for well under twice the time; a higher
            // rate decayed by a cosine ends short runs nearer a minimum. The autoencoder
            // gets nearly all of the ten minutes: it bounds what any translation reaches.
            Preset::Small => {
                AeTrainConfig { epochs: 16, batch: 16, lr: 2e-3, lr_final: Some(1e-4), checkpoint_every: 2, ..paper }
            }
            Preset::Long => {
                AeTrainConfig { epochs: 100, batch: 16, lr: 2e-3, lr_final: Some(1e-4), checkpoint_every: 10, ..paper }
            }
        }
    }

    pub fn translator(self) -> TranslatorConfig {
        let paper = TranslatorConfig::default();
        match self {
            Preset::Paper => paper,
            // 300 codes a domain make one batch of 128 an epoch: iterations are counted,
            // not epochs. Six times as many moved the held-out IOU by under 0.01.
            Preset::Small => {
                TranslatorConfig { epochs: 100, lr_halve_every: 50, iterations_per_epoch: Some(1), ..paper }
            }
            Preset::Long => {
                TranslatorConfig { epochs: 100, lr_halve_every: 50, iterations_per_epoch: Some(3), ..paper }
            }
        }
    }
}
