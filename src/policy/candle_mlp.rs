//! The policy MLP of `mlp.rs` built from candle-nn parts and trained with
//! candle's autograd (`loss.backward()`) and optimiser, on any candle device:
//! the GPU path of `pvrkit train --device cuda`. On the CPU the fused path of
//! `mlp.rs` is ~5× faster and is the one chosen; this one must agree with it
//! (see the tests: same initial weights, same batches → the same weights).
//!
//! The network is the fused path's, parameter for parameter: LayerNorm with
//! ε = 1e-5 (mean and biased variance over the input row, affine γ/β) →
//! Linear → ReLU → … → Linear → optional tanh, the tensors named as in the
//! safetensors file (`norm.weight`, `layers.0.weight`, …). It starts from an
//! [`Mlp`]'s parameters and hands its weights back as an [`Mlp`], which is
//! what a run directory stores and what acts.
//!
//! The optimiser is `candle_nn::AdamW` with weight decay 0, which is Adam as
//! PyTorch (and the fused path) computes it: m and v with β = (0.9, 0.999),
//! `θ −= lr · (m / (1 − β₁ᵗ)) / (√(v / (1 − β₂ᵗ)) + ε)`, ε = 1e-8. The fused
//! path computes the same expression as `(lr / (1 − β₁ᵗ)) · m / (√v / √(1 − β₂ᵗ) + ε)`
//! with its bias corrections in f32 (candle: f64, then scales the tensors), so
//! the two agree up to rounding, not bit for bit.

use candle_core::{DType, Device, Module, Tensor};
use candle_nn::{Linear, Optimizer, ParamsAdamW, VarBuilder, VarMap};

use super::mlp::{Mlp, MlpConfig, OutputActivation};
use super::training::{Batch, Learner};
use crate::kernels::LAYER_NORM_EPS;
use crate::{Error, Result};

/// The MLP being trained with candle.
pub struct CandleMlp {
    config: MlpConfig,
    device: Device,
    norm_weight: Tensor,
    norm_bias: Tensor,
    layers: Vec<Linear>,
    optimiser: candle_nn::AdamW,
    /// Each parameter tensor (sharing its Var's storage, so it sees every
    /// update) and its place in the flat parameter vector of [`Mlp`].
    parameters: Vec<(String, Tensor, std::ops::Range<usize>)>,
}

impl CandleMlp {
    /// `initial`'s parameters on `device`, with Adam at learning rate `lr`.
    pub fn new(initial: &Mlp, lr: f32, device: &Device) -> Result<Self> {
        let mut varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, device);
        let mut parameters = Vec::new();
        for (name, shape, range) in initial.named_tensors() {
            // The builder makes each Var (zeros), then it takes the fast path's values.
            let tensor = vb
                .get_with_hints(shape.as_slice(), &name, candle_nn::Init::Const(0.0))
                .and_then(|tensor| {
                    let values = &initial.parameters()[range.clone()];
                    varmap.set_one(&name, Tensor::from_slice(values, shape.as_slice(), device)?)?;
                    Ok(tensor)
                })
                .map_err(|e| candle_error(&format!("copying {name} to {device:?}"), e))?;
            parameters.push((name, tensor, range));
        }
        let find = |name: &str| {
            parameters
                .iter()
                .find(|(n, _, _)| n == name)
                .map(|(_, tensor, _)| tensor.clone())
                .ok_or_else(|| Error::InvalidArgument(format!("the MLP has no tensor {name}")))
        };
        let config = initial.config().clone();
        let norm_weight = find("norm.weight")?;
        let norm_bias = find("norm.bias")?;
        let layers = (0..=config.hidden.len())
            .map(|i| {
                let weight = find(&format!("layers.{i}.weight"))?;
                let bias = find(&format!("layers.{i}.bias"))?;
                Ok(Linear::new(weight, Some(bias)))
            })
            .collect::<Result<Vec<_>>>()?;
        let optimiser =
            adam(varmap.all_vars(), lr).map_err(|e| candle_error("creating Adam", e))?;
        Ok(CandleMlp {
            config,
            device: device.clone(),
            norm_weight,
            norm_bias,
            layers,
            optimiser,
            parameters,
        })
    }

    /// The outputs of `x` (`rows × input_dim`), as a graph autograd can differentiate.
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        // Not candle_nn::LayerNorm: on contiguous inputs it runs a fused op
        // without a backward pass, and γ, β would get no gradient.
        let (d, k) = (self.config.input_dim, self.config.normalised_inputs());
        let mut h = if k == d {
            candle_nn::ops::layer_norm_slow(x, &self.norm_weight, &self.norm_bias, LAYER_NORM_EPS)?
        } else {
            // The features standardised, the rest as they are (γ, β past k get no gradient).
            let normed = candle_nn::ops::layer_norm_slow(
                &x.narrow(1, 0, k)?,
                &self.norm_weight.narrow(0, 0, k)?,
                &self.norm_bias.narrow(0, 0, k)?,
                LAYER_NORM_EPS,
            )?;
            Tensor::cat(&[&normed, &x.narrow(1, k, d - k)?], 1)?
        };
        let last = self.layers.len() - 1;
        for (l, layer) in self.layers.iter().enumerate() {
            h = layer.forward(&h)?;
            if l < last {
                h = h.relu()?;
            } else if self.config.output_activation == OutputActivation::Tanh {
                h = h.tanh()?;
            }
        }
        Ok(h)
    }

    /// One Adam step on rows of inputs and targets; the batch's mean squared
    /// error before the update (the fused path's loss).
    pub fn step(&mut self, inputs: &[f32], targets: &[f32]) -> Result<f32> {
        let (d, outputs) = (self.config.input_dim, self.config.output_dim);
        let rows = inputs.len() / d;
        if rows == 0 || inputs.len() % d != 0 || targets.len() != rows * outputs {
            return Err(Error::InvalidArgument(format!(
                "training batch of {} input values ({d}-d rows) with {} target values",
                inputs.len(),
                targets.len()
            )));
        }
        let loss = (|| {
            let x = Tensor::from_slice(inputs, (rows, d), &self.device)?;
            let y = Tensor::from_slice(targets, (rows, outputs), &self.device)?;
            let loss = self.forward(&x)?.sub(&y)?.sqr()?.mean_all()?;
            self.optimiser.backward_step(&loss)?;
            loss.to_scalar::<f32>()
        })()
        .map_err(|e| candle_error("training step", e))?;
        Ok(loss)
    }

    /// The current weights as the fused path's network.
    pub fn to_mlp(&self) -> Result<Mlp> {
        let total = self
            .parameters
            .iter()
            .map(|(_, _, r)| r.end)
            .max()
            .unwrap_or(0);
        let mut params = vec![0.0f32; total];
        for (name, tensor, range) in &self.parameters {
            let values = tensor
                .flatten_all()
                .and_then(|t| t.to_vec1::<f32>())
                .map_err(|e| candle_error(&format!("reading {name}"), e))?;
            params[range.clone()].copy_from_slice(&values);
        }
        Mlp::from_parameters(self.config.clone(), params)
    }
}

impl Learner for CandleMlp {
    type Trained = Mlp;

    fn window(&self) -> usize {
        1
    }

    fn step(&mut self, batch: &Batch) -> Result<f32> {
        let (inputs, targets) = batch.single_steps("the MLP")?;
        CandleMlp::step(self, inputs, targets)
    }

    fn finish(self) -> Result<Mlp> {
        self.to_mlp()
    }
}

/// PyTorch's Adam (β 0.9/0.999, ε 1e-8, no weight decay) as candle's AdamW.
pub(super) fn adam(vars: Vec<candle_core::Var>, lr: f32) -> candle_core::Result<candle_nn::AdamW> {
    let params = ParamsAdamW {
        lr: f64::from(lr),
        beta1: 0.9,
        beta2: 0.999,
        eps: 1e-8,
        weight_decay: 0.0,
    };
    candle_nn::AdamW::new(vars, params)
}

fn candle_error(context: &str, source: candle_core::Error) -> Error {
    Error::PolicyModel {
        policy: "mlp (candle)".into(),
        context: context.into(),
        source,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::policy::mlp::Trainer;
    use crate::policy::training::{run_steps, Dataset, Sampling, TrainConfig};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    const STEPS: usize = 200;

    fn config() -> MlpConfig {
        MlpConfig {
            input_dim: 40,
            hidden: vec![64, 32],
            output_dim: 4,
            output_activation: OutputActivation::Tanh,
            norm_width: None,
        }
    }

    /// 512 rows of a smooth target the MLP can learn, inputs off-centre so
    /// the LayerNorm matters.
    fn problem() -> (Vec<f32>, Vec<f32>) {
        let mut rng = ChaCha8Rng::seed_from_u64(21);
        let x: Vec<f32> = (0..512 * 40)
            .map(|_| rng.random::<f32>() * 3.0 - 1.0)
            .collect();
        let y = x
            .chunks_exact(40)
            .flat_map(|r| {
                [
                    (r[0] * r[1] + r[2]).sin() * 0.8,
                    (r[3] - r[4] * r[5]) * 0.3,
                    (r[6] + r[7]).tanh(),
                    r[8..20].iter().sum::<f32>() * 0.05,
                ]
            })
            .collect();
        (x, y)
    }

    fn train_config(lr: f32) -> TrainConfig {
        TrainConfig {
            steps: STEPS,
            batch: 16,
            lr,
            seed: 5,
            sampling: Sampling::Uniform,
            log_every: 1,
        }
    }

    /// Both engines from the same initial weights through the same batches
    /// (the engine's own sampler, from the same seed).
    fn both(lr: f32, norm_width: Option<usize>) -> ((Mlp, Vec<f32>), (Mlp, Vec<f32>)) {
        let (x, y) = problem();
        let data = Dataset::new(&x, 40, &y, 4).unwrap();
        let initial = Mlp::seeded(
            MlpConfig {
                norm_width,
                ..config()
            },
            5,
        )
        .unwrap();
        let run = |learner_is_candle: bool| {
            let mut rng = ChaCha8Rng::seed_from_u64(5);
            rng.set_stream(1);
            let tc = train_config(lr);
            let (mlp, curve) = if learner_is_candle {
                let learner = CandleMlp::new(&initial, lr, &Device::Cpu).unwrap();
                run_steps(learner, &data, &tc, &mut rng, 0, &|_, _, _| {}).unwrap()
            } else {
                let learner = Trainer::new(initial.clone(), lr, 1);
                run_steps(learner, &data, &tc, &mut rng, 0, &|_, _, _| {}).unwrap()
            };
            (mlp, curve.iter().map(|p| p.loss).collect::<Vec<f32>>())
        };
        (run(false), run(true))
    }

    /// |a − b| ≤ 1e-5 · max(1, |a|): absolute for the weights near or below
    /// 1 in size (nearly all), relative above.
    fn max_scaled_difference(a: &[f32], b: &[f32]) -> f32 {
        a.iter()
            .zip(b)
            .map(|(a, b)| (a - b).abs() / a.abs().max(1.0))
            .fold(0.0, f32::max)
    }

    #[test]
    fn candle_and_the_fused_path_agree_after_200_steps() {
        // The whole row normalised, and (--input-norm features) its first 32 inputs only.
        for (lr, norm_width) in [(1e-4f32, None), (1e-3, None), (1e-3, Some(32))] {
            let ((fused, fused_curve), (candle, candle_curve)) = both(lr, norm_width);
            assert_eq!(fused.config(), candle.config());
            let initial = Mlp::seeded(fused.config().clone(), 5).unwrap();
            if let Some(width) = norm_width {
                // γ, β past the normalised inputs stay 1 and 0 on both paths.
                for trained in [&fused, &candle] {
                    let p = trained.parameters();
                    assert!(p[width..40].iter().all(|&g| g == 1.0));
                    assert!(p[40 + width..80].iter().all(|&b| b == 0.0));
                }
            }
            let moved = max_scaled_difference(initial.parameters(), fused.parameters());
            assert!(
                moved > 1e-3,
                "lr {lr}: training moved the weights by only {moved}"
            );
            let max_abs = fused
                .parameters()
                .iter()
                .zip(candle.parameters())
                .map(|(a, b)| (a - b).abs())
                .fold(0.0f32, f32::max);
            let scaled = max_scaled_difference(fused.parameters(), candle.parameters());
            let loss_gap = fused_curve
                .iter()
                .zip(&candle_curve)
                .map(|(a, b)| (a - b).abs() / a.abs())
                .fold(0.0f32, f32::max);
            eprintln!(
                "lr {lr}: after {STEPS} steps max |fused − candle| over every parameter {max_abs:e} \
                 (scaled {scaled:e}); loss curves differ by at most {loss_gap:e} (relative)"
            );
            assert!(scaled <= 1e-5, "lr {lr}: weights differ by {scaled}");
            assert_eq!(fused_curve.len(), STEPS);
            assert_eq!(candle_curve.len(), STEPS);
            for (step, (a, b)) in fused_curve.iter().zip(&candle_curve).enumerate() {
                assert!(
                    (a - b).abs() <= 1e-5 * a.abs().max(1e-3),
                    "lr {lr}, step {}: loss {a} vs {b}",
                    step + 1
                );
            }
            assert!(fused_curve[STEPS - 1] < fused_curve[0]);
        }
    }

    #[test]
    fn the_engine_trains_on_candle_from_the_same_seed() {
        // Through train_each_on, as `pvrkit train` calls it: same seed, same
        // initial weights and batches on either engine.
        let (x, y) = problem();
        let data = Dataset::new(&x, 40, &y, 4).unwrap();
        let mut tc = train_config(1e-3);
        tc.steps = 50;
        tc.log_every = 10;
        let run = |engine| {
            let shape = crate::policy::MlpShape {
                hidden: config().hidden,
                output_activation: OutputActivation::Tanh,
                norm_width: None,
            };
            crate::policy::train_each_on(
                &data,
                &shape,
                &[tc.clone()],
                engine,
                &|_, _, _| {},
                &|_, t| Ok(t),
            )
            .unwrap()
            .remove(0)
        };
        let fused = run(crate::policy::Engine::FusedCpu);
        let candle = run(crate::policy::Engine::CandleCpu);
        assert_eq!(fused.curve.len(), 5);
        let diff = max_scaled_difference(fused.mlp.parameters(), candle.mlp.parameters());
        assert!(diff <= 1e-5, "{diff}");
        assert_ne!(
            fused.mlp.parameters(),
            Mlp::seeded(config(), 5).unwrap().parameters()
        );
    }

    #[test]
    fn the_first_gradient_step_matches_the_fused_adam_step() {
        // Adam's first step moves each parameter by lr against its gradient's
        // sign, so one step compares the gradients' signs everywhere.
        let (x, y) = problem();
        let initial = Mlp::seeded(config(), 9).unwrap();
        let mut fused = Trainer::new(initial.clone(), 1e-3, 1);
        let mut candle = CandleMlp::new(&initial, 1e-3, &Device::Cpu).unwrap();
        let (a, b) = (
            fused.step(&x[..32 * 40], &y[..32 * 4]).unwrap(),
            candle.step(&x[..32 * 40], &y[..32 * 4]).unwrap(),
        );
        assert!((a - b).abs() < 1e-6, "loss {a} vs {b}");
        let after = candle.to_mlp().unwrap();
        let diff = max_scaled_difference(fused.mlp().parameters(), after.parameters());
        assert!(diff < 1e-6, "{diff}");
    }
}
