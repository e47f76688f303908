//! The MLP with action chunks: the paper's MLP on single steps, predicting
//! the next `chunk` actions at once — the CT's chunk targets, masked loss and
//! chunk executions without its attention over a context. The ablation
//! Table II lacks: what the CT gains from chunking alone.

use std::collections::HashMap;
use std::path::Path;
use std::time::Instant;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::cache::ACTION_DIM;
use crate::policy::chunks::{check_fits, chunk_targets, ChunkActor, ChunkExecution};
use crate::policy::device::Engine;
use crate::policy::kind::{options_of, About, PolicyType};
use crate::policy::mlp::{Mlp, MlpConfig, Trainer};
use crate::policy::recipe::{Hyperparameters, InputLayout, PolicySettings};
use crate::policy::seam::Policy;
use crate::policy::training::{
    for_each_config, run_steps, Batch, Dataset, Learner, Observer, TrainConfig, TrainedPolicy,
};
use crate::policy::types::mlp::{MlpArgs, MlpSettings};
use crate::policy::weights_file::WeightsFile;
use crate::{defaults, Error, Result};

pub struct MlpChunkType;

const NAME: &str = "mlp-chunk";
/// The weights file's header entry: the MLP's architecture and the chunk.
const HEADER_KEY: &str = "pvrkit.mlp_chunk";

static ABOUT: About = About {
    name: NAME,
    title: "Chunked MLP",
    help: "The paper's MLP predicting a chunk of the next actions (the CT's chunks without its attention)",
    describe: "an mlp-chunk (MLP with action chunks) policy",
    metadata_key: HEADER_KEY,
};

/// Its settings: the MLP's, and the chunk (run.json: `chunk` beside `hidden`, …).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
struct Settings {
    chunk: usize,
    #[serde(flatten)]
    mlp: MlpSettings,
}

impl Settings {
    /// From the type's own keys: `chunk`, the rest the MLP's (unknown keys refused there).
    fn from_keys(mut keys: toml::Table) -> std::result::Result<Settings, String> {
        let chunk = match keys.remove("chunk") {
            None => defaults::CT_CHUNK,
            Some(value) => value
                .as_integer()
                .and_then(|n| usize::try_from(n).ok())
                .ok_or_else(|| format!("chunk = {value}: expected a positive integer"))?,
        };
        let mlp: MlpSettings = keys
            .try_into()
            .map_err(|e: toml::de::Error| e.to_string())?;
        Ok(Settings { chunk, mlp })
    }
}

/// Its options of `pvrkit train`: the MLP's, and `--chunk` (shared with the CT, whose it is too).
fn chunk_of(matches: &clap::ArgMatches) -> usize {
    matches
        .try_get_one::<usize>("chunk")
        .ok()
        .flatten()
        .copied()
        .unwrap_or(defaults::CT_CHUNK)
}

/// The weights file's header: the network and the chunk it predicts.
#[derive(Serialize, Deserialize)]
struct Header {
    mlp: MlpConfig,
    chunk: usize,
}

/// A trained chunked MLP, acting step by step.
#[derive(Clone, Debug)]
pub struct ChunkedMlp {
    mlp: Mlp,
    chunk: usize,
    actor: ChunkActor,
    /// `act_batch`'s episodes, one per index.
    batch: Vec<ChunkActor>,
}

impl Policy for ChunkedMlp {
    fn input_dim(&self) -> usize {
        self.mlp.config().input_dim
    }

    fn output_dim(&self) -> usize {
        self.mlp.config().output_dim / self.chunk
    }

    fn save(&self, path: &Path, metadata: &HashMap<String, String>) -> Result<()> {
        let header = Header {
            mlp: self.mlp.config().clone(),
            chunk: self.chunk,
        };
        self.mlp.save_under(path, HEADER_KEY, &header, metadata)
    }

    fn reset(&mut self) {
        self.actor.reset();
        self.batch.clear();
    }

    fn act(&mut self, input: &[f32]) -> Result<[f32; ACTION_DIM]> {
        let mlp = &self.mlp;
        self.actor.act(self.chunk, || mlp.predict(input))
    }

    fn act_batch(&mut self, inputs: &[&[f32]]) -> Result<Vec<[f32; ACTION_DIM]>> {
        let execution = self.actor.execution;
        if self.batch.len() < inputs.len() {
            self.batch
                .resize_with(inputs.len(), || ChunkActor::new(execution));
        }
        let mlp = &self.mlp;
        self.batch
            .iter_mut()
            .zip(inputs)
            .map(|(actor, input)| actor.act(self.chunk, || mlp.predict(input)))
            .collect()
    }

    fn chunk_execution(&self) -> Option<ChunkExecution> {
        Some(self.actor.execution)
    }

    fn set_chunk_execution(&mut self, execution: ChunkExecution) {
        self.actor.execution = execution;
        for actor in &mut self.batch {
            actor.execution = execution;
        }
    }

    fn clone_box(&self) -> Box<dyn Policy> {
        Box::new(self.clone())
    }

    fn as_any(&self) -> &dyn std::any::Any {
        self
    }
}

/// One masked step on a batch of rows and their chunk targets (`chunk`
/// actions, then `chunk` flags of which lie inside the episode).
struct ChunkLearner {
    trainer: Trainer,
    chunk: usize,
    targets: Vec<f32>,
    mask: Vec<f32>,
}

impl Learner for ChunkLearner {
    type Trained = Mlp;

    fn window(&self) -> usize {
        1
    }

    fn step(&mut self, batch: &Batch) -> Result<f32> {
        let (inputs, targets) = batch.single_steps("the chunked MLP")?;
        let actions = self.chunk * ACTION_DIM;
        self.targets.clear();
        self.mask.clear();
        for row in targets.chunks_exact(actions + self.chunk) {
            let (chunk, inside) = row.split_at(actions);
            self.targets.extend_from_slice(chunk);
            self.mask
                .extend(inside.iter().flat_map(|&flag| [flag; ACTION_DIM]));
        }
        self.trainer.step_masked(inputs, &self.targets, &self.mask)
    }

    fn finish(self) -> Result<Mlp> {
        Ok(self.trainer.into_mlp())
    }
}

impl PolicyType for MlpChunkType {
    fn about(&self) -> &'static About {
        &ABOUT
    }

    fn defaults(&self) -> Hyperparameters {
        let settings = Settings {
            chunk: defaults::CT_CHUNK,
            mlp: MlpSettings::paper(),
        };
        Hyperparameters::shared(
            PolicySettings::of(&settings).expect("the chunked MLP's settings are JSON fields"),
            "mse over every chunk element inside the episode",
            "orthogonal weights, zero biases, LayerNorm 1/0 (PVM-Robotics)",
        )
    }

    fn add_options(&self, command: clap::Command) -> clap::Command {
        // Its options are the MLP's and the CT's --chunk, which those types add.
        command
    }

    fn settings_from_options(&self, matches: &clap::ArgMatches) -> Result<PolicySettings> {
        let options: MlpArgs = options_of(matches)?;
        PolicySettings::of(&Settings {
            chunk: chunk_of(matches),
            mlp: MlpSettings {
                input_norm: options.input_norm.unwrap_or_default(),
                ..MlpSettings::paper()
            },
        })
    }

    fn options_given(&self, _matches: &clap::ArgMatches) -> Vec<&'static str> {
        Vec::new()
    }

    fn accepts_option(&self, option: &str) -> bool {
        ["--input-norm", "--chunk"].contains(&option)
    }

    fn settings_from_table(
        &self,
        table: toml::Table,
    ) -> std::result::Result<PolicySettings, String> {
        PolicySettings::of(&Settings::from_keys(table)?).map_err(|e| e.to_string())
    }

    fn check(&self, settings: &PolicySettings) -> Result<()> {
        let own: Settings = settings.read(NAME)?;
        if own.chunk == 0 || own.mlp.hidden.contains(&0) {
            return Err(Error::InvalidArgument(format!(
                "the chunked MLP needs a chunk of at least 1 action and hidden widths of at least 1 \
                 (chunk {}, hidden {:?})",
                own.chunk, own.mlp.hidden
            )));
        }
        Ok(())
    }

    fn check_episodes(
        &self,
        settings: &PolicySettings,
        longest: usize,
        source: &Path,
    ) -> Result<()> {
        let chunk = settings.read::<Settings>(NAME)?.chunk;
        check_fits("--chunk", chunk, longest, source)
    }

    fn acts_in_chunks(&self) -> bool {
        true
    }

    fn trains_on_gpu(&self) -> bool {
        false
    }

    fn train_each(
        &self,
        data: &Dataset,
        settings: &PolicySettings,
        layout: &InputLayout,
        configs: &[TrainConfig],
        engine: Engine,
        observer: Observer,
        finish: &(dyn Fn(usize, TrainedPolicy) -> Result<()> + Sync),
    ) -> Result<()> {
        if engine != Engine::FusedCpu {
            return Err(Error::InvalidArgument(format!(
                "the chunked MLP trains on the fused CPU path only (--device cpu), not {engine}"
            )));
        }
        let own: Settings = settings.read(NAME)?;
        let chunk = own.chunk;
        let targets = chunk_targets(data.targets, data.output_dim, data.episodes, chunk);
        let chunked = Dataset::new(
            data.inputs,
            data.input_dim,
            &targets,
            chunk * (data.output_dim + 1),
        )?
        .with_episodes(data.episodes)?;
        let architecture = own
            .mlp
            .shape(layout)
            .config(data.input_dim, chunk * data.output_dim);
        // As the MLP: weights from stream 0 of the seed, batches from stream 1.
        let one = |index: usize, config: &TrainConfig, threads: usize| {
            let started = Instant::now();
            let mut init_rng = ChaCha8Rng::seed_from_u64(config.seed);
            let mut sample_rng = ChaCha8Rng::seed_from_u64(config.seed);
            sample_rng.set_stream(1);
            let learner = ChunkLearner {
                trainer: Trainer::new(
                    Mlp::new(architecture.clone(), &mut init_rng)?,
                    config.lr,
                    threads,
                ),
                chunk,
                targets: Vec::new(),
                mask: Vec::new(),
            };
            let (mlp, curve) =
                run_steps(learner, &chunked, config, &mut sample_rng, index, observer)?;
            let policy = Box::new(ChunkedMlp {
                mlp,
                chunk,
                actor: ChunkActor::default(),
                batch: Vec::new(),
            });
            finish(
                index,
                TrainedPolicy::new(policy, curve, started.elapsed().as_secs_f64()),
            )
        };
        for_each_config(configs, true, one)?;
        Ok(())
    }

    fn read_weights(
        &self,
        path: &Path,
        others: &[(&'static str, String)],
    ) -> Result<Box<dyn Policy>> {
        let file = WeightsFile::read(path, HEADER_KEY, others)?;
        let header: Header = file.config(HEADER_KEY)?;
        if header.chunk == 0 || header.mlp.output_dim != header.chunk * ACTION_DIM {
            return Err(crate::policy::weights_file::bad_weights(
                path,
                format!(
                    "{HEADER_KEY}: an MLP of {} outputs does not predict chunks of {} actions",
                    header.mlp.output_dim, header.chunk
                ),
            ));
        }
        Ok(Box::new(ChunkedMlp {
            mlp: Mlp::from_file(&file, header.mlp)?,
            chunk: header.chunk,
            actor: ChunkActor::default(),
            batch: Vec::new(),
        }))
    }
}

#[cfg(test)]
mod tests {
    use std::ops::Range;
    use std::sync::Mutex;

    use rand::Rng;

    use super::*;
    use crate::policy::kind::PolicyKind;
    use crate::policy::training::Sampling;

    /// Three episodes of 9, 14 and 6 steps of 6-d inputs and smooth actions.
    fn episodes() -> (Vec<f32>, Vec<f32>, Vec<Range<usize>>) {
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let (mut inputs, mut actions, mut episodes) = (Vec::new(), Vec::new(), Vec::new());
        for length in [9usize, 14, 6] {
            let start = episodes.last().map_or(0, |e: &Range<usize>| e.end);
            episodes.push(start..start + length);
            for t in 0..length {
                let x: Vec<f32> = (0..6).map(|_| rng.random::<f32>() - 0.5).collect();
                let phase = t as f32 / length as f32;
                actions.extend([phase.sin(), x[0] * 0.5, -phase, x[1] * x[2]].map(|a| a * 0.8));
                inputs.extend(x);
            }
        }
        (inputs, actions, episodes)
    }

    fn settings(chunk: usize) -> PolicySettings {
        let table = toml::Table::from_iter([
            ("chunk".to_string(), toml::Value::Integer(chunk as i64)),
            (
                "hidden".to_string(),
                toml::Value::Array(vec![16.into(), 8.into()]),
            ),
        ]);
        MlpChunkType.settings_from_table(table).unwrap()
    }

    fn config() -> TrainConfig {
        TrainConfig {
            steps: 60,
            batch: 8,
            lr: 3e-3,
            seed: 2,
            sampling: Sampling::Uniform,
            log_every: 20,
        }
    }

    /// Trains one policy of `kind` with `settings` and hands it back.
    fn train(kind: &dyn PolicyType, settings: &PolicySettings) -> Box<dyn Policy> {
        let (inputs, actions, episodes) = episodes();
        let data = Dataset::new(&inputs, 6, &actions, ACTION_DIM)
            .unwrap()
            .with_episodes(&episodes)
            .unwrap();
        let layout = InputLayout::new(2, crate::augment::Augmentation::None);
        let trained = Mutex::new(None);
        let finish = |_: usize, policy: TrainedPolicy| {
            *trained.lock().unwrap() = Some(policy.policy);
            Ok(())
        };
        let observer = |_: usize, _: usize, _: f32| {};
        kind.train_each(
            &data,
            settings,
            &layout,
            &[config()],
            Engine::FusedCpu,
            &observer,
            &finish,
        )
        .unwrap();
        trained.into_inner().unwrap().unwrap()
    }

    #[test]
    fn a_chunk_of_one_is_the_papers_mlp_bit_for_bit() {
        let mlp_settings = PolicySettings::of(&MlpSettings {
            hidden: vec![16, 8],
            ..MlpSettings::paper()
        })
        .unwrap();
        let plain = train(&crate::policy::types::mlp::MlpType, &mlp_settings);
        let chunked = train(&MlpChunkType, &settings(1));
        let plain = plain.as_any().downcast_ref::<Mlp>().unwrap();
        let chunked = chunked.as_any().downcast_ref::<ChunkedMlp>().unwrap();
        assert_eq!(plain.parameters(), chunked.mlp.parameters());
    }

    #[test]
    fn it_acts_in_every_chunk_execution_and_reads_back_as_itself() {
        let mut policy = train(&MlpChunkType, &settings(3));
        let network = policy
            .as_any()
            .downcast_ref::<ChunkedMlp>()
            .unwrap()
            .mlp
            .clone();
        assert_eq!(network.config().output_dim, 3 * ACTION_DIM);
        let (inputs, _, _) = episodes();
        let rows: Vec<&[f32]> = inputs.chunks_exact(6).take(5).collect();
        let chunk_at = |t: usize| network.predict(rows[t]).unwrap();
        let action = |chunk: &[f32], k: usize| -> [f32; ACTION_DIM] {
            chunk[k * ACTION_DIM..(k + 1) * ACTION_DIM]
                .try_into()
                .unwrap()
        };
        let run = |policy: &mut Box<dyn Policy>, execution| {
            policy.set_chunk_execution(execution);
            policy.reset();
            rows.iter()
                .map(|row| policy.act(row).unwrap())
                .collect::<Vec<_>>()
        };
        // Receding: the first action of each step's own chunk.
        let receding = run(&mut policy, ChunkExecution::Receding);
        assert!((0..5).all(|t| receding[t] == action(&chunk_at(t), 0)));
        // Open loop: steps 0..3 from the chunk of step 0, steps 3, 4 from step 3's.
        let open = run(&mut policy, ChunkExecution::OpenLoop);
        assert_eq!(open[2], action(&chunk_at(0), 2));
        assert_eq!(open[4], action(&chunk_at(3), 1));
        // Temporal ensemble: at step 0 the one chunk there is.
        let ensemble = run(&mut policy, ChunkExecution::TemporalEnsemble);
        assert_eq!(ensemble[0], receding[0]);
        assert_ne!(ensemble[2], receding[2]);
        // A batch of two episodes (the rows, and the rows backwards): each as alone.
        let backwards: Vec<&[f32]> = rows.iter().rev().copied().collect();
        for (execution, forwards) in [
            (ChunkExecution::Receding, &receding),
            (ChunkExecution::OpenLoop, &open),
            (ChunkExecution::TemporalEnsemble, &ensemble),
        ] {
            let mut alone = policy.clone();
            alone.set_chunk_execution(execution);
            alone.reset();
            policy.set_chunk_execution(execution);
            policy.reset();
            for t in 0..5 {
                let both = policy.act_batch(&[rows[t], backwards[t]]).unwrap();
                assert_eq!(both, [forwards[t], alone.act(backwards[t]).unwrap()]);
            }
        }

        let dir = std::env::temp_dir().join(format!("pvrkit-mlp-chunk-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("weights.safetensors");
        policy.save(&path, &HashMap::new()).unwrap();
        let kind = PolicyKind::named(NAME).unwrap();
        let mut again = kind.load(&path).unwrap();
        assert_eq!(again.output_dim(), ACTION_DIM);
        assert_eq!(run(&mut again, ChunkExecution::OpenLoop), open);
        let error = PolicyKind::default().load(&path).unwrap_err().to_string();
        assert!(
            error.contains("an mlp-chunk (MLP with action chunks) policy"),
            "{error}"
        );
        std::fs::remove_dir_all(&dir).ok();
    }
}
