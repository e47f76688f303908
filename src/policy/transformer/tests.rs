//! The causal transformer against PyTorch's fixture, candle against the fused
//! passes, and acting in each chunk mode.

use std::collections::HashMap;
use std::ops::Range;
use std::path::Path;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use safetensors::tensor::SafeTensors;

use super::candle::CandleTransformer;
use super::*;
use crate::cache::ACTION_DIM;
use crate::encoders::closed_form;
use crate::policy::chunks::{chunk_targets, ChunkExecution};
use crate::policy::device::Engine;
use crate::policy::kind::PolicyKind;
use crate::policy::seam::Policy;
use crate::policy::training::{Dataset, Sampling, TrainConfig, TrainedPolicy};

fn small(input_dim: usize) -> TransformerConfig {
    TransformerConfig {
        input_dim,
        action_dim: ACTION_DIM,
        shape: TransformerShape {
            width: 16,
            heads: 2,
            mlp_ratio: 2,
            dropout: 0.0,
            context: 4,
            chunk: 3,
        },
    }
}

fn closed_form_network(config: TransformerConfig) -> CausalTransformer {
    let values = config.parameter_shapes().into_iter().map(|(name, shape)| {
        let values = closed_form::values(&name, &shape);
        (name, shape, values)
    });
    CausalTransformer::from_values(config, values).unwrap()
}

struct Fixture {
    tensors: HashMap<String, (Vec<usize>, Vec<f32>)>,
    config: TransformerConfig,
    lr: f32,
}

/// tests/fixtures/policy/ct_parity.safetensors, made by
/// scripts/fixtures/make_transformer_fixture.py with PyTorch.
fn fixture() -> Fixture {
    let path =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/policy/ct_parity.safetensors");
    let bytes = std::fs::read(&path).unwrap();
    let (_, header) = SafeTensors::read_metadata(&bytes).unwrap();
    let meta: serde_json::Value =
        serde_json::from_str(&header.metadata().clone().unwrap()["config"]).unwrap();
    let size = |key: &str| meta[key].as_u64().unwrap() as usize;
    let config = TransformerConfig {
        input_dim: size("input_dim"),
        action_dim: size("action_dim"),
        shape: TransformerShape {
            width: size("width"),
            heads: size("heads"),
            mlp_ratio: size("mlp_hidden") / size("width"),
            dropout: 0.0,
            context: size("context"),
            chunk: size("chunk"),
        },
    };
    let file = SafeTensors::deserialize(&bytes).unwrap();
    let tensors = file
        .tensors()
        .into_iter()
        .map(|(name, view)| {
            let values = view
                .data()
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect();
            (name, (view.shape().to_vec(), values))
        })
        .collect();
    Fixture {
        tensors,
        config,
        lr: meta["lr"].as_f64().unwrap() as f32,
    }
}

fn max_difference(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f32::max)
}

/// The fixture's targets in `chunk_targets`' layout: per step the chunk's
/// actions, then its validity flags.
fn fixture_targets(fixture: &Fixture) -> Vec<f32> {
    let c = fixture.config.shape.chunk;
    let a = fixture.config.action_dim;
    let actions = &fixture.tensors["target"].1;
    let valid = &fixture.tensors["valid"].1;
    actions
        .chunks_exact(c * a)
        .zip(valid.chunks_exact(c))
        .flat_map(|(actions, valid)| actions.iter().chain(valid).copied())
        .collect()
}

#[test]
fn the_forward_pass_and_one_adam_step_match_pytorch() {
    let fixture = fixture();
    let network = closed_form_network(fixture.config);
    let input = &fixture.tensors["input"].1;
    let mask = &fixture.tensors["mask"].1;
    let output = network.predict(input, mask).unwrap();
    let forward_gap = max_difference(&output, &fixture.tensors["output"].1);
    assert!(forward_gap <= 1e-5, "forward differs by {forward_gap}");

    let targets = fixture_targets(&fixture);
    let mut fused = FusedLearner::new(&network, fixture.lr, 0, 2);
    let mut candle =
        CandleTransformer::new(&network, fixture.lr, 0, &candle_core::Device::Cpu).unwrap();
    let steps = [
        (
            fused.step_on(input, &targets, mask).unwrap(),
            fused.to_network(),
        ),
        (
            candle.step_on(input, &targets, mask).unwrap(),
            candle.to_network().unwrap(),
        ),
    ];
    for (engine, (loss, after)) in ["fused", "candle"].iter().zip(steps) {
        check_one_adam_step(&fixture, engine, loss, &after);
    }
}

fn check_one_adam_step(fixture: &Fixture, engine: &str, loss: f32, after: &CausalTransformer) {
    let expected_loss = fixture.tensors["loss"].1[0];
    assert!(
        (loss - expected_loss).abs() <= 1e-5,
        "{engine}: loss {loss} vs {expected_loss}"
    );
    let width = fixture.config.shape.width;
    for (name, _, values) in after.parameter_values() {
        let expected = &fixture.tensors[&format!("after.{name}")].1;
        if name == "block.self_attn.in_proj_bias" {
            // The key bias's gradient is 0 in exact arithmetic (softmax ignores
            // a constant per query), so Adam's first step moves it by an amount
            // set by rounding noise: only within lr of PyTorch's.
            let keys = width..2 * width;
            let gap = max_difference(&values[keys.clone()], &expected[keys.clone()]);
            assert!(gap <= 1.1 * fixture.lr, "{engine}: {name} (keys): {gap}");
            let others: Vec<usize> = (0..values.len()).filter(|i| !keys.contains(i)).collect();
            let pick = |v: &[f32]| others.iter().map(|&i| v[i]).collect::<Vec<_>>();
            let gap = max_difference(&pick(&values), &pick(expected));
            assert!(gap <= 1e-5, "{engine}: {name}: {gap}");
        } else {
            let gap = max_difference(&values, expected);
            assert!(
                gap <= 1e-5,
                "{engine}: {name} after one Adam step differs by {gap}"
            );
        }
    }
}

#[test]
fn a_future_step_never_changes_an_earlier_output() {
    let config = small(10);
    let network = CausalTransformer::seeded(config, 3).unwrap();
    let (w, d) = (config.shape.context, config.input_dim);
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let inputs: Vec<f32> = (0..2 * w * d)
        .map(|_| rng.random_range(-2.0..2.0))
        .collect();
    let mask = [vec![1.0; w], vec![0.0, 1.0, 1.0, 1.0]].concat();
    let before = network.predict(&inputs, &mask).unwrap();
    let per_position = config.head_outputs();
    for changed in 1..w {
        let mut altered = inputs.clone();
        for s in 0..2 {
            // Not a constant shift: the input LayerNorm would take it away.
            let row = &mut altered[(s * w + changed) * d..(s * w + changed + 1) * d];
            for (k, v) in row.iter_mut().enumerate() {
                *v += 0.5 * k as f32;
            }
        }
        let after = network.predict(&altered, &mask).unwrap();
        for s in 0..2 {
            for p in 0..w {
                let at = |o: &[f32]| {
                    o[(s * w + p) * per_position..(s * w + p + 1) * per_position].to_vec()
                };
                if p < changed {
                    assert_eq!(
                        at(&before),
                        at(&after),
                        "sample {s}: position {p} saw step {changed}"
                    );
                } else if p == changed {
                    assert_ne!(at(&before), at(&after), "step {changed} changed nothing");
                }
            }
        }
    }
}

/// Episodes of lengths 9, 14 and 6 whose actions follow from the inputs of
/// the step and the one before it, so a window helps.
fn episodes() -> (Vec<f32>, Vec<f32>, Vec<Range<usize>>) {
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let (mut inputs, mut actions, mut episodes) = (Vec::new(), Vec::new(), Vec::new());
    for length in [9usize, 14, 6] {
        let start = actions.len() / ACTION_DIM;
        let mut previous = [0.0f32; 6];
        for _ in 0..length {
            let row: [f32; 6] = std::array::from_fn(|_| rng.random_range(-1.0..1.0));
            inputs.extend_from_slice(&row);
            actions.extend([
                (row[0] + previous[1]).tanh() * 0.8,
                (row[2] * 0.5 - previous[3]).tanh() * 0.8,
                row[4] * 0.5,
                previous[5] * 0.5,
            ]);
            previous = row;
        }
        episodes.push(start..start + length);
    }
    (inputs, actions, episodes)
}

fn train_config(seed: u64, steps: usize) -> TrainConfig {
    TrainConfig {
        steps,
        batch: 16,
        lr: 3e-3,
        seed,
        sampling: Sampling::Uniform,
        log_every: 50,
    }
}

fn train(seeds: &[u64], steps: usize) -> Vec<TrainedPolicy> {
    train_on(seeds, steps, small(6).shape, Engine::FusedCpu)
}

fn train_on(
    seeds: &[u64],
    steps: usize,
    shape: TransformerShape,
    engine: Engine,
) -> Vec<TrainedPolicy> {
    let (inputs, actions, episodes) = episodes();
    let data = Dataset::new(&inputs, 6, &actions, ACTION_DIM)
        .unwrap()
        .with_episodes(&episodes)
        .unwrap();
    let configs: Vec<TrainConfig> = seeds.iter().map(|&s| train_config(s, steps)).collect();
    train_each(
        &data,
        &configs,
        shape,
        engine,
        &|_, _, _| {},
        &|_, trained| Ok(trained),
    )
    .unwrap()
}

fn weights(trained: &TrainedPolicy) -> Vec<f32> {
    trained
        .policy
        .as_any()
        .downcast_ref::<CausalTransformer>()
        .unwrap()
        .params()
        .to_vec()
}

#[test]
fn training_lowers_the_loss_and_a_seed_fixes_the_weights() {
    let runs = train(&[1, 2, 1], 300);
    let curve = &runs[0].curve;
    assert_eq!(curve.len(), 6);
    let (first, last) = (curve[0].loss, curve[5].loss);
    assert!(last < 0.5 * first, "loss {first} → {last}");
    assert_eq!(weights(&runs[0]), weights(&runs[2]));
    assert_ne!(weights(&runs[0]), weights(&runs[1]));
    // Three seeds trained side by side on one core each; alone, on every core: the same bits.
    let alone = train(&[1], 300);
    assert_eq!(weights(&runs[0]), weights(&alone[0]));
}

#[test]
fn the_fused_path_and_candle_agree_after_training_with_dropout() {
    let mut shape = small(6).shape;
    shape.dropout = 0.2;
    let fused = train_on(&[3], 60, shape, Engine::FusedCpu);
    let candle = train_on(&[3], 60, shape, Engine::CandleCpu);
    let initial = CausalTransformer::seeded(small(6), 3).unwrap();
    let moved = max_difference(&weights(&fused[0]), initial.params());
    assert!(moved > 1e-2, "training moved the weights by {moved}");
    // Not the weights themselves: the key bias gets no gradient in exact
    // arithmetic, so Adam walks it by ±lr on rounding noise, differently in
    // each engine — without changing the function.
    let (inputs, _, _) = episodes();
    let windows = &inputs[..4 * 6];
    let mask = [1.0f32; 4];
    let outputs = |trained: &TrainedPolicy| {
        let network = trained
            .policy
            .as_any()
            .downcast_ref::<CausalTransformer>()
            .unwrap();
        network.predict(windows, &mask).unwrap()
    };
    let gap = max_difference(&outputs(&fused[0]), &outputs(&candle[0]));
    assert!(gap <= 1e-4, "fused vs candle outputs after 60 steps: {gap}");
    for (x, y) in fused[0].curve.iter().zip(&candle[0].curve) {
        assert!(
            (x.loss - y.loss).abs() <= 1e-4 * x.loss.max(1e-3),
            "{x:?} vs {y:?}"
        );
    }
}

#[test]
fn a_batch_of_several_shards_gives_the_same_bits_on_any_thread_count() {
    // 150 windows: three shards (64, 64, 22) of the fused learner's step.
    let config = small(6);
    let (w, c) = (config.shape.context, config.shape.chunk);
    let samples = 150;
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let inputs: Vec<f32> = (0..samples * w * 6)
        .map(|_| rng.random_range(-1.0..1.0))
        .collect();
    let mask: Vec<f32> = (0..samples * w)
        .map(|i| if i % w < (i / w) % w { 0.0 } else { 1.0 })
        .collect();
    let targets: Vec<f32> = (0..samples * w)
        .flat_map(|_| {
            let actions: Vec<f32> = (0..c * ACTION_DIM)
                .map(|_| rng.random_range(-0.9..0.9))
                .collect();
            let valid: Vec<f32> = (0..c).map(|k| if k + 1 < c { 1.0 } else { 0.0 }).collect();
            [actions, valid].concat()
        })
        .collect();
    let network = CausalTransformer::seeded(config, 5).unwrap();
    let trained = |threads: usize| {
        let mut learner = FusedLearner::new(&network, 1e-3, 0, threads);
        let losses: Vec<f32> = (0..3)
            .map(|_| learner.step_on(&inputs, &targets, &mask).unwrap())
            .collect();
        (losses, learner.to_network())
    };
    let (losses, one) = trained(1);
    for threads in [2, 3] {
        let (other_losses, other) = trained(threads);
        assert_eq!(losses, other_losses, "{threads} threads");
        assert_eq!(one.params(), other.params(), "{threads} threads");
    }
    // The shards' summed gradient is the whole batch's: candle's one step agrees.
    let mut fused = FusedLearner::new(&network, 1e-3, 0, 2);
    let mut candle = CandleTransformer::new(&network, 1e-3, 0, &candle_core::Device::Cpu).unwrap();
    let fused_loss = fused.step_on(&inputs, &targets, &mask).unwrap();
    let candle_loss = candle.step_on(&inputs, &targets, &mask).unwrap();
    assert!((fused_loss - candle_loss).abs() <= 1e-5 * candle_loss);
    let window = &inputs[..4 * w * 6];
    let outputs = |n: &CausalTransformer| n.predict(window, &mask[..4 * w]).unwrap();
    let gap = max_difference(
        &outputs(&fused.to_network()),
        &outputs(&candle.to_network().unwrap()),
    );
    assert!(gap <= 1e-4, "fused vs candle after one step: {gap}");
}

#[test]
fn chunk_targets_hold_the_next_actions_inside_the_episode() {
    // Two episodes of 3 and 2 steps, 1-d actions equal to the row index.
    let actions = [0.0, 1.0, 2.0, 3.0, 4.0];
    let targets = chunk_targets(&actions, 1, &[0..3, 3..5], 2);
    assert_eq!(
        targets,
        vec![
            0.0, 1.0, 1.0, 1.0, // row 0: actions 0, 1, both inside
            1.0, 2.0, 1.0, 1.0, //
            2.0, 0.0, 1.0, 0.0, // row 2: the episode ends after it
            3.0, 4.0, 1.0, 1.0, //
            4.0, 0.0, 1.0, 0.0,
        ]
    );
}

/// The window of the last `context` rows before and at `t`, padded at the front.
fn offline_chunk(network: &CausalTransformer, rows: &[Vec<f32>], t: usize) -> Vec<f32> {
    let config = network.config;
    let (w, d) = (config.shape.context, config.input_dim);
    let first = (t + 1).saturating_sub(w);
    let pad = w - (t + 1 - first);
    let mut inputs = vec![0.0; w * d];
    let mut mask = vec![0.0; w];
    for (slot, row) in rows[first..=t].iter().enumerate() {
        inputs[(pad + slot) * d..(pad + slot + 1) * d].copy_from_slice(row);
        mask[pad + slot] = 1.0;
    }
    let out = network.predict(&inputs, &mask).unwrap();
    out[(w - 1) * config.head_outputs()..].to_vec()
}

#[test]
fn acting_gives_the_offline_forward_of_the_same_windows() {
    let config = small(6);
    let mut network = CausalTransformer::seeded(config, 8).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let rows: Vec<Vec<f32>> = (0..11)
        .map(|_| (0..6).map(|_| rng.random_range(-1.0..1.0)).collect())
        .collect();
    let chunks: Vec<Vec<f32>> = (0..rows.len())
        .map(|t| offline_chunk(&network, &rows, t))
        .collect();
    let action = |chunk: &[f32], k: usize| chunk[k * 4..(k + 1) * 4].to_vec();
    let c = config.shape.chunk;
    for mode in [
        ChunkExecution::Receding,
        ChunkExecution::OpenLoop,
        ChunkExecution::TemporalEnsemble,
    ] {
        network.set_chunk_execution(mode);
        for _episode in 0..2 {
            Policy::reset(&mut network);
            for (t, row) in rows.iter().enumerate() {
                let acted = network.act(row).unwrap().to_vec();
                let expected = match mode {
                    ChunkExecution::Receding => action(&chunks[t], 0),
                    ChunkExecution::OpenLoop => action(&chunks[t - t % c], t % c),
                    ChunkExecution::TemporalEnsemble => {
                        let made: Vec<usize> = (t.saturating_sub(c - 1)..=t).collect();
                        let mut sum = vec![0.0f32; 4];
                        let mut total = 0.0;
                        for (i, &m) in made.iter().enumerate() {
                            let weight = (-0.01 * i as f32).exp();
                            for (s, a) in sum.iter_mut().zip(action(&chunks[m], t - m)) {
                                *s += weight * a;
                            }
                            total += weight;
                        }
                        sum.iter().map(|s| s / total).collect()
                    }
                };
                let gap = max_difference(&acted, &expected);
                assert!(gap <= 1e-6, "{mode}, step {t}: {acted:?} vs {expected:?}");
            }
        }
    }
}

#[test]
fn weights_files_round_trip_and_the_mlp_reader_names_them() {
    let network = CausalTransformer::seeded(small(6), 5).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("weights.safetensors");
    let metadata = HashMap::from([("pvrkit.task".to_string(), "drawer-open".to_string())]);
    network.save(&path, &metadata).unwrap();
    let (read, read_metadata) = CausalTransformer::load(&path).unwrap();
    assert_eq!(read.config, network.config);
    assert_eq!(read.params(), network.params());
    assert_eq!(read_metadata, metadata);
    let first = std::fs::read(&path).unwrap();
    network.save(&path, &metadata).unwrap();
    assert_eq!(
        first,
        std::fs::read(&path).unwrap(),
        "same weights, same bytes"
    );
    let error = PolicyKind::default().load(&path).unwrap_err().to_string();
    assert!(
        error.contains("weights.safetensors") && error.contains("ct"),
        "{error}"
    );
}

#[test]
fn bad_shapes_are_refused_with_the_option_named() {
    let mut shape = TransformerShape::paper();
    shape.heads = 3;
    assert!(shape.check().unwrap_err().to_string().contains("--heads 3"));
    let mut shape = TransformerShape::paper();
    shape.dropout = 1.0;
    assert!(shape.check().unwrap_err().to_string().contains("--dropout"));
    let mut shape = TransformerShape::paper();
    shape.chunk = 0;
    assert!(shape.check().unwrap_err().to_string().contains("--chunk"));
}

#[test]
fn a_batch_of_episodes_acts_as_each_would_alone() {
    // Sizes off the matmul tiles (width 24, 12 outputs, 37 inputs); episodes
    // of different rows, one of them left out of the later calls.
    let config = TransformerConfig {
        input_dim: 37,
        action_dim: ACTION_DIM,
        shape: TransformerShape {
            width: 24,
            heads: 3,
            mlp_ratio: 2,
            dropout: 0.0,
            context: 5,
            chunk: 3,
        },
    };
    let network = CausalTransformer::seeded(config, 4).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let steps = 13;
    let rows: Vec<Vec<Vec<f32>>> = (0..6)
        .map(|_| {
            (0..steps)
                .map(|_| (0..37).map(|_| rng.random_range(-2.0..2.0)).collect())
                .collect()
        })
        .collect();
    let acting = |t: usize| if t < 7 { rows.len() } else { rows.len() - 1 };
    for mode in [
        ChunkExecution::Receding,
        ChunkExecution::OpenLoop,
        ChunkExecution::TemporalEnsemble,
    ] {
        let mut batched = network.clone();
        batched.set_chunk_execution(mode);
        let mut alone: Vec<CausalTransformer> = rows.iter().map(|_| batched.clone()).collect();
        for _episode in 0..2 {
            Policy::reset(&mut batched);
            alone.iter_mut().for_each(|n| Policy::reset(n));
            for t in 0..steps {
                let inputs: Vec<&[f32]> = rows[..acting(t)].iter().map(|r| &r[t][..]).collect();
                let got = batched.act_batch(&inputs).unwrap();
                for (e, input) in inputs.iter().enumerate() {
                    let want = alone[e].act(input).unwrap();
                    assert_eq!(got[e], want, "{mode}, step {t}, episode {e}");
                }
            }
        }
        // `act`'s own episode is apart from the batch's.
        let mut fresh = batched.clone();
        Policy::reset(&mut fresh);
        assert_eq!(
            batched.act(&rows[0][0]).unwrap(),
            fresh.act(&rows[0][0]).unwrap()
        );
    }
}
