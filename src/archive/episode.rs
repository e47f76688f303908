//! Reading one episode file: metadata, then every step's robot data and camera
//! frames in step order.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use mcap::records::Record;
use prost::Message;

use super::meta::{EpisodeMeta, Outcome, EPISODE_RECORD, OUTCOME_RECORD};
use super::scan::{self, Corruption, End};
use crate::image::RgbImage;
use crate::proto::{foxglove::RawImage, pvrkit::Step, RAW_IMAGE_SCHEMA, STEP_SCHEMA};
use crate::{Error, Result};

/// The topic of per-step robot data.
pub const STEP_TOPIC: &str = "/robot/step";

/// One step: the robot data and one frame per camera (in `EpisodeMeta::cameras` order).
#[derive(Clone, Debug)]
pub struct StepRecord {
    pub step: Step,
    pub log_time_ns: u64,
    pub frames: Vec<RgbImage>,
}

/// What a cut-off file still held.
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize)]
pub struct Truncation {
    /// Byte offset of the first record that was cut off.
    pub offset: u64,
    /// Steps recovered (complete with robot data and every camera's frame).
    pub steps_recovered: u32,
}

/// A fully read episode.
#[derive(Clone, Debug)]
pub struct Episode {
    pub path: PathBuf,
    pub meta: EpisodeMeta,
    /// `None` when the file was cut off before the outcome record.
    pub outcome: Option<Outcome>,
    /// Steps 0, 1, ... without gaps, each with all its frames.
    pub steps: Vec<StepRecord>,
    /// Set when the file has no footer.
    pub truncation: Option<Truncation>,
    /// Things that are readable but wrong (gaps, duplicates, stray messages,
    /// unexpected schemas); `pvrkit archive validate` reports them.
    pub anomalies: Vec<String>,
}

/// The metadata of an episode, read without opening its chunks.
#[derive(Clone, Debug)]
pub struct EpisodeSummary {
    pub path: PathBuf,
    pub meta: EpisodeMeta,
    pub outcome: Option<Outcome>,
    pub truncated: bool,
    pub bytes: u64,
}

fn read_file(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|source| Error::io(path, source))
}

fn corrupt(path: &Path, corruption: Corruption) -> Error {
    Error::CorruptMcap {
        path: path.to_path_buf(),
        offset: corruption.offset,
        reason: corruption.reason,
    }
}

/// Collects the two metadata records while walking a file.
#[derive(Default)]
struct MetadataRecords {
    episode: Option<BTreeMap<String, String>>,
    outcome: Option<BTreeMap<String, String>>,
}

impl MetadataRecords {
    fn take(&mut self, record: &Record<'_>) -> bool {
        let Record::Metadata(metadata) = record else {
            return false;
        };
        match metadata.name.as_str() {
            EPISODE_RECORD => self.episode = Some(metadata.metadata.clone()),
            OUTCOME_RECORD => self.outcome = Some(metadata.metadata.clone()),
            _ => {}
        }
        true
    }

    fn parse(self, path: &Path) -> Result<(EpisodeMeta, Option<Outcome>)> {
        let episode = self.episode.ok_or_else(|| Error::BadEpisode {
            path: path.to_path_buf(),
            reason: format!("no '{EPISODE_RECORD}' metadata record: not a pvrkit episode file"),
        })?;
        let meta = EpisodeMeta::parse(path, &episode)?;
        let outcome = self
            .outcome
            .map(|map| Outcome::parse(path, &map))
            .transpose()?;
        Ok((meta, outcome))
    }
}

impl EpisodeSummary {
    /// Reads the metadata records only (cheap: chunks stay compressed).
    pub fn read(path: &Path) -> Result<Self> {
        let buf = read_file(path)?;
        let mut records = MetadataRecords::default();
        let end = scan::walk(&buf, false, &mut |item| {
            records.take(&item.record);
            Ok(())
        })
        .map_err(|corruption| corrupt(path, corruption))?;
        let (meta, outcome) = records.parse(path)?;
        Ok(EpisodeSummary {
            path: path.to_path_buf(),
            meta,
            outcome,
            truncated: end != End::Complete,
            bytes: buf.len() as u64,
        })
    }
}

/// Where a channel's messages go.
enum ChannelRole {
    Step,
    Camera(usize),
    Unknown(String),
}

/// Decoded messages by step index, before assembly.
#[derive(Default)]
struct Collected {
    steps: BTreeMap<u32, (u64, Step)>,
    frames: Vec<BTreeMap<u32, (u64, RgbImage)>>,
    anomalies: Vec<String>,
}

impl Episode {
    /// Reads every message of the file. A cut-off file yields what its
    /// complete chunks hold (see `truncation`); a corrupted one is an error
    /// naming the file and the byte offset.
    pub fn read(path: &Path) -> Result<Self> {
        let buf = read_file(path)?;
        let mut records = MetadataRecords::default();
        let mut schemas: HashMap<u16, (String, String)> = HashMap::new();
        let mut channels: HashMap<u16, ChannelRole> = HashMap::new();
        // Messages are decoded after the walk, once the cameras are known from
        // the metadata (which comes first in a well-formed file, but need not).
        let mut messages: Vec<(u16, mcap::records::MessageHeader, Vec<u8>)> = Vec::new();
        let mut channel_info: HashMap<u16, (String, u16, String)> = HashMap::new();
        let end = scan::walk(&buf, true, &mut |item| {
            match item.record {
                ref record if records.take(record) => {}
                Record::Schema { header, .. } => {
                    schemas.insert(header.id, (header.name, header.encoding));
                }
                Record::Channel(channel) => {
                    channel_info.insert(
                        channel.id,
                        (channel.topic, channel.schema_id, channel.message_encoding),
                    );
                }
                Record::Message { header, data } => {
                    messages.push((header.channel_id, header, data.into_owned()));
                }
                _ => {}
            }
            Ok(())
        })
        .map_err(|corruption| corrupt(path, corruption))?;
        let (meta, outcome) = records.parse(path)?;

        let mut collected = Collected {
            frames: vec![BTreeMap::new(); meta.cameras.len()],
            ..Default::default()
        };
        for (id, (topic, schema_id, encoding)) in &channel_info {
            let schema = schemas.get(schema_id);
            let schema_name = schema.map(|(name, _)| name.as_str()).unwrap_or("");
            let expected = if topic == STEP_TOPIC {
                Some(STEP_SCHEMA)
            } else if meta
                .cameras
                .iter()
                .any(|camera| &EpisodeMeta::camera_topic(camera) == topic)
            {
                Some(RAW_IMAGE_SCHEMA)
            } else {
                None
            };
            let role = match expected {
                Some(want) if schema_name != want || encoding != "protobuf" => {
                    collected.anomalies.push(format!(
                        "topic {topic} has schema '{schema_name}' with message encoding \
                         '{encoding}', expected '{want}' protobuf"
                    ));
                    ChannelRole::Unknown(topic.clone())
                }
                Some(_) if topic == STEP_TOPIC => ChannelRole::Step,
                Some(_) => ChannelRole::Camera(
                    meta.cameras
                        .iter()
                        .position(|camera| &EpisodeMeta::camera_topic(camera) == topic)
                        .unwrap_or_default(),
                ),
                None => ChannelRole::Unknown(topic.clone()),
            };
            channels.insert(*id, role);
        }

        for (channel_id, header, data) in messages {
            match channels.get(&channel_id) {
                Some(ChannelRole::Step) => {
                    let step =
                        Step::decode(data.as_slice()).map_err(|error| Error::BadMessage {
                            path: path.to_path_buf(),
                            topic: STEP_TOPIC.into(),
                            schema: STEP_SCHEMA.into(),
                            log_time_ns: header.log_time,
                            reason: error.to_string(),
                        })?;
                    if collected
                        .steps
                        .insert(step.index, (header.log_time, step))
                        .is_some()
                    {
                        collected.anomalies.push(format!(
                            "step {} appears twice on {STEP_TOPIC}",
                            header.sequence
                        ));
                    }
                }
                Some(ChannelRole::Camera(camera)) => {
                    let topic = EpisodeMeta::camera_topic(&meta.cameras[*camera]);
                    let image = decode_image(path, &topic, header.log_time, &data)?;
                    match image {
                        Ok(image) => {
                            if collected.frames[*camera]
                                .insert(header.sequence, (header.log_time, image))
                                .is_some()
                            {
                                collected.anomalies.push(format!(
                                    "step {} has two frames on {topic}",
                                    header.sequence
                                ));
                            }
                        }
                        Err(problem) => collected
                            .anomalies
                            .push(format!("{topic}, step {}: {problem}", header.sequence)),
                    }
                }
                Some(ChannelRole::Unknown(topic)) => collected.anomalies.push(format!(
                    "message on unexpected topic {topic} at log time {} ns",
                    header.log_time
                )),
                None => collected.anomalies.push(format!(
                    "message on undeclared channel {channel_id} at log time {} ns",
                    header.log_time
                )),
            }
        }

        let (steps, mut anomalies) = assemble(&meta, collected, end != End::Complete);
        let truncation = match end {
            End::Complete => None,
            End::Truncated { offset } => Some(Truncation {
                offset,
                steps_recovered: steps.len() as u32,
            }),
        };
        if truncation.is_none() && outcome.is_none() {
            anomalies.push(format!("no '{OUTCOME_RECORD}' metadata record"));
        }
        Ok(Episode {
            path: path.to_path_buf(),
            meta,
            outcome,
            steps,
            truncation,
            anomalies,
        })
    }

    /// The progress label of step `n`: n / (L - 1), with L the episode length
    /// (0 for a one-step episode).
    pub fn progress(&self, n: usize) -> f32 {
        let length = self.steps.len();
        if length <= 1 {
            0.0
        } else {
            n as f32 / (length - 1) as f32
        }
    }
}

/// Decodes a `foxglove.RawImage`; the inner `Err` is a readable problem with
/// the image (not with the protobuf) that validation reports.
fn decode_image(
    path: &Path,
    topic: &str,
    log_time_ns: u64,
    data: &[u8],
) -> Result<std::result::Result<RgbImage, String>> {
    let raw = RawImage::decode(data).map_err(|error| Error::BadMessage {
        path: path.to_path_buf(),
        topic: topic.into(),
        schema: RAW_IMAGE_SCHEMA.into(),
        log_time_ns,
        reason: error.to_string(),
    })?;
    if raw.encoding != "rgb8" {
        return Ok(Err(format!("encoding '{}', expected 'rgb8'", raw.encoding)));
    }
    // In u128 the size of any u32 × u32 image is exact: a damaged size cannot
    // wrap round to the length of the data.
    let row = raw.width as u128 * 3;
    let bytes = row * raw.height as u128;
    if raw.step as u128 != row || raw.data.len() as u128 != bytes {
        return Ok(Err(format!(
            "{}x{} rgb8 image with step {} holds {} bytes, expected step {row} and {bytes} bytes",
            raw.width,
            raw.height,
            raw.step,
            raw.data.len(),
        )));
    }
    Ok(Ok(RgbImage {
        width: raw.width,
        height: raw.height,
        data: raw.data,
    }))
}

/// Builds the gap-free run of complete steps from 0 and lists whatever does
/// not fit it. In a cut-off file the step being written when the cut came may
/// be incomplete: that one is expected, not an anomaly.
fn assemble(
    meta: &EpisodeMeta,
    mut collected: Collected,
    truncated: bool,
) -> (Vec<StepRecord>, Vec<String>) {
    let mut steps = Vec::new();
    let mut anomalies = std::mem::take(&mut collected.anomalies);
    let mut next = 0u32;
    while let Some((log_time_ns, step)) = collected.steps.remove(&next) {
        let frames: Option<Vec<RgbImage>> = collected
            .frames
            .iter_mut()
            .map(|frames| frames.remove(&next).map(|(_, image)| image))
            .collect();
        let Some(frames) = frames else {
            collected.steps.insert(next, (log_time_ns, step));
            break;
        };
        steps.push(StepRecord {
            step,
            log_time_ns,
            frames,
        });
        next += 1;
    }
    if truncated {
        collected.steps.remove(&next);
        for frames in &mut collected.frames {
            frames.remove(&next);
        }
    }
    if let Some(&first) = collected.steps.keys().next() {
        anomalies.push(format!(
            "steps continue after a gap: step {next} is incomplete or missing, but {} more \
             step message(s) follow from step {first}",
            collected.steps.len()
        ));
    }
    for (camera, frames) in meta.cameras.iter().zip(&collected.frames) {
        if let Some(&first) = frames.keys().next() {
            anomalies.push(format!(
                "{} frame(s) on {} have no matching step (first: step {first})",
                frames.len(),
                EpisodeMeta::camera_topic(camera)
            ));
        }
    }
    (steps, anomalies)
}
