//! Parity of each architecture and of the preprocessing with the reference
//! implementations (torchvision, timm, HF transformers, PIL), from fixtures made
//! by scripts/fixtures/make_encoder_fixtures.py on closed-form weights. The
//! weights are rebuilt here from the same formula (pvrkit::encoders::closed_form);
//! torch is not needed.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use pvrkit::encoders::checkpoint;
use pvrkit::encoders::clip::ClipConfig;
use pvrkit::encoders::closed_form;
use pvrkit::encoders::preprocess::{self, InputRange, Interpolation, Preprocess};
use pvrkit::encoders::resnet::{ResNet, ResNetConfig};
use pvrkit::encoders::vit::{self, VitConfig};
use pvrkit::encoders::{registry, Family};
use pvrkit::image::RgbImage;

fn fixture_path(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/encoders")
        .join(name)
}

struct Fixture {
    tensors: HashMap<String, Tensor>,
    metadata: HashMap<String, String>,
}

impl Fixture {
    fn open(name: &str) -> Fixture {
        let path = fixture_path(name);
        let bytes = std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        let (_, meta) =
            safetensors::SafeTensors::read_metadata(&bytes).expect("safetensors header");
        let metadata = meta.metadata().clone().unwrap_or_default();
        let tensors =
            candle_core::safetensors::load_buffer(&bytes, &Device::Cpu).expect("fixture tensors");
        Fixture { tensors, metadata }
    }

    fn tensor(&self, name: &str) -> &Tensor {
        self.tensors
            .get(name)
            .unwrap_or_else(|| panic!("fixture has no tensor {name}"))
    }

    /// The reference state dict's names and shapes, as the script recorded them.
    fn state_dict_names(&self) -> Vec<(String, Vec<usize>)> {
        serde_json::from_str(&self.metadata["state_dict"]).expect("state_dict metadata")
    }

    /// Closed-form weights for the reference's names.
    fn weights(&self) -> BTreeMap<String, Tensor> {
        closed_form::state_dict(&self.state_dict_names()).expect("closed-form weights")
    }
}

/// The closed-form network input (same formula as the script's `model_input`).
fn model_input(n: usize, size: usize) -> Tensor {
    let tri = |v: i64| {
        let v = v.rem_euclid(512);
        if v < 256 {
            v
        } else {
            511 - v
        }
    };
    let mut data = Vec::with_capacity(n * 3 * size * size);
    for b in 0..n as i64 {
        for c in 0..3i64 {
            for y in 0..size as i64 {
                for x in 0..size as i64 {
                    let v = tri((3 + 4 * b) * x
                        + (5 - 2 * b) * y
                        + 40 * c
                        + 17 * b
                        + (x * y) / (16 + 16 * b));
                    data.push(((v as f64 / 255.0 - 0.45) / 0.25) as f32);
                }
            }
        }
    }
    Tensor::from_vec(data, (n, 3, size, size), &Device::Cpu).unwrap()
}

/// Max |a - b| and max |b| (the output's scale).
fn errors(got: &Tensor, want: &Tensor) -> (f32, f32) {
    assert_eq!(got.dims(), want.dims(), "shape");
    let g: Vec<f32> = got.flatten_all().unwrap().to_vec1().unwrap();
    let w: Vec<f32> = want.flatten_all().unwrap().to_vec1().unwrap();
    let err = g
        .iter()
        .zip(&w)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    let scale = w.iter().map(|b| b.abs()).fold(0f32, f32::max);
    (err, scale)
}

fn assert_close(what: &str, got: &Tensor, want: &Tensor, rel: f32) {
    let (err, scale) = errors(got, want);
    println!(
        "{what}: max abs error {err:.3e}, output scale {scale:.3}, relative {:.3e}",
        err / scale
    );
    assert!(
        err <= rel * scale,
        "{what}: max abs error {err} > {rel} x scale {scale}"
    );
}

fn check_names(id: &str, expected: &[(String, Vec<usize>)], w: &BTreeMap<String, Tensor>) {
    checkpoint::check(id, Path::new("<fixture>"), expected, w).unwrap_or_else(|e| panic!("{e}"));
}

fn resnet_parity(fixture: &str, config: ResNetConfig) {
    let f = Fixture::open(fixture);
    let w = f.weights();
    // The reference's state dict (minus fc, and minus integer buffers) is exactly what the model expects.
    let w: BTreeMap<String, Tensor> = w
        .into_iter()
        .filter(|(k, _)| !k.starts_with("fc."))
        .collect();
    check_names(fixture, &config.expected(), &w);
    let model = ResNet::new(&config, &w, &pvrkit::encoders::Placement::cpu()).unwrap();
    let x = model_input(2, 224);
    let stages = model.stage_means(&x).unwrap();
    for (name, got) in ["maxpool", "layer1", "layer2", "layer3", "layer4"]
        .iter()
        .zip(&stages)
    {
        let (err, scale) = errors(got, f.tensor(&format!("{name}.channel_mean")));
        println!("  {fixture} {name} channel means: max abs error {err:.3e} (scale {scale:.3})");
    }
    assert_close(
        fixture,
        &model.forward(&x).unwrap(),
        f.tensor("output"),
        1e-4,
    );
}

#[test]
fn resnet50_matches_torchvision() {
    resnet_parity("resnet50.safetensors", ResNetConfig::resnet50());
}

#[test]
fn resnet18_matches_torchvision() {
    resnet_parity("resnet18.safetensors", ResNetConfig::resnet18());
}

#[test]
fn vit_b16_matches_timm() {
    let f = Fixture::open("vit_b16.safetensors");
    let config = VitConfig::base16();
    let w = f.weights();
    check_names("vit_b16", &config.expected(), &w);
    let model = config
        .build(&w, &pvrkit::encoders::Placement::cpu())
        .unwrap();
    let x = model_input(2, 224);
    assert_close(
        "vit_b16 (CPU fast path)",
        &model.forward(&x).unwrap(),
        f.tensor("output"),
        1e-4,
    );
    assert_close(
        "vit_b16 (candle ops)",
        &model.forward_candle(&x).unwrap(),
        f.tensor("output"),
        1e-4,
    );
}

#[test]
fn dinov2_b14_matches_timm_with_resized_pos_embed() {
    let f = Fixture::open("vit_b14_dinov2.safetensors");
    let config = VitConfig::dinov2_base14();
    let w = f.weights();
    check_names("dinov2", &config.expected(), &w);
    // The position embedding resized from 37x37 to 16x16, both ways.
    let published = &w["pos_embed"];
    let hub = vit::resize_pos_embed_dinov2(published, 16)
        .unwrap()
        .narrow(2, 0, 16)
        .unwrap();
    assert_close(
        "pos_embed dinov2 hub resize",
        &hub,
        f.tensor("pos_embed.dinov2_hub.channels0to15"),
        1e-5,
    );
    let timm = vit::resize_pos_embed_timm(published, 16)
        .unwrap()
        .narrow(2, 0, 16)
        .unwrap();
    assert_close(
        "pos_embed timm resize",
        &timm,
        f.tensor("pos_embed.timm.channels0to15"),
        1e-5,
    );
    let model = config
        .build(&w, &pvrkit::encoders::Placement::cpu())
        .unwrap();
    let x = model_input(2, 224);
    assert_close(
        "dinov2_b14",
        &model.forward(&x).unwrap(),
        f.tensor("output"),
        1e-4,
    );
}

#[test]
fn clip_b16_matches_transformers() {
    let f = Fixture::open("clip_b16.safetensors");
    let config = ClipConfig::base16();
    let entry = registry::entry("clip-vitb16-openai").unwrap();
    assert_eq!(entry.arch, registry::Arch::Clip(config.clone()));
    let layout = entry.layout.unwrap();
    // HF names → OpenAI's, as a user's HF safetensors file would be loaded.
    let (w, _) = layout.normalise(String::new(), f.weights()).unwrap();
    check_names("clip_b16", &config.expected(), &w);
    let model = config
        .build(&w, &pvrkit::encoders::Placement::cpu())
        .unwrap();
    let x = model_input(2, 224);
    assert_close(
        "clip_b16 (CPU fast path)",
        &model.forward(&x).unwrap(),
        f.tensor("output"),
        1e-4,
    );
    assert_close(
        "clip_b16 (candle ops)",
        &model.forward_candle(&x).unwrap(),
        f.tensor("output"),
        1e-4,
    );
}

/// The paper's CLIP (OpenCLIP, LAION-2B) against open_clip's own image tower:
/// nn.GELU where OpenAI's has QuickGELU, same names.
#[test]
fn openclip_b16_matches_open_clip() {
    let f = Fixture::open("clip_b16_openclip.safetensors");
    assert!(f.metadata["reference"].contains("GELU"), "{:?}", f.metadata);
    let entry = registry::entry("clip-vitb16").unwrap();
    let registry::Arch::Clip(config) = &entry.arch else {
        panic!("clip-vitb16 is not a CLIP")
    };
    assert!(!config.quick_gelu);
    let (w, _) = entry
        .layout
        .unwrap()
        .normalise(String::new(), f.weights())
        .unwrap();
    check_names("clip_b16_openclip", &config.expected(), &w);
    let model = config
        .build(&w, &pvrkit::encoders::Placement::cpu())
        .unwrap();
    let x = model_input(2, 224);
    for (what, got) in [
        ("CPU fast path", model.forward(&x).unwrap()),
        ("candle ops", model.forward_candle(&x).unwrap()),
    ] {
        // The reference is float64; float32 itself is 4e-4 off it on these weights.
        assert_close(
            &format!("openclip_b16 ({what})"),
            &got,
            f.tensor("output"),
            1e-3,
        );
    }
    // QuickGELU in its place is measurably not this model.
    let quick = ClipConfig::base16()
        .build(&w, &pvrkit::encoders::Placement::cpu())
        .unwrap();
    let (err, scale) = errors(&quick.forward(&x).unwrap(), f.tensor("output"));
    assert!(
        err > 1e-2 * scale,
        "QuickGELU matches too: {err} of {scale}"
    );
}

fn to_image(t: &Tensor) -> RgbImage {
    let (h, w, _) = t.dims3().unwrap();
    RgbImage {
        width: w as u32,
        height: h as u32,
        data: t.flatten_all().unwrap().to_vec1::<u8>().unwrap(),
    }
}

#[derive(serde::Deserialize)]
struct Case {
    case: String,
    source: String,
    resize: u32,
    crop: u32,
    interpolation: String,
}

#[test]
fn resize_and_crop_match_torchvision_on_pil_byte_for_byte() {
    let f = Fixture::open("preprocess.safetensors");
    let cases: Vec<Case> = serde_json::from_str(&f.metadata["cases"]).unwrap();
    assert!(cases.len() >= 8);
    for case in cases {
        let filter = match case.interpolation.as_str() {
            "bilinear" => Interpolation::Bilinear,
            "bicubic" => Interpolation::Bicubic,
            other => panic!("unknown interpolation {other}"),
        };
        let p = Preprocess::resize_crop(case.resize, filter, case.crop, [0.0; 3], [1.0; 3]);
        let got = p
            .geometry(&to_image(f.tensor(&format!("source.{}", case.source))))
            .unwrap();
        let want = to_image(f.tensor(&case.case));
        assert_eq!(
            (got.width, got.height),
            (want.width, want.height),
            "{}",
            case.case
        );
        let diffs = got
            .data
            .iter()
            .zip(&want.data)
            .filter(|(a, b)| a != b)
            .count();
        let max = got
            .data
            .iter()
            .zip(&want.data)
            .map(|(a, b)| (i16::from(*a) - i16::from(*b)).abs())
            .max()
            .unwrap_or(0);
        println!(
            "{}: {diffs} of {} bytes differ (max {max})",
            case.case,
            got.data.len()
        );
        assert_eq!(
            diffs, 0,
            "{}: {diffs} bytes differ, max difference {max}",
            case.case
        );
    }
}

#[test]
fn normalisation_matches_to_tensor_and_normalize() {
    let f = Fixture::open("preprocess.safetensors");
    let crop = to_image(f.tensor(&f.metadata["normalized_from"].trim_matches('"').to_string()));
    let cases = [
        (
            "imagenet",
            preprocess::IMAGENET_MEAN,
            preprocess::IMAGENET_STD,
            InputRange::Unit,
        ),
        (
            "swav",
            preprocess::IMAGENET_MEAN,
            preprocess::SWAV_STD,
            InputRange::Unit,
        ),
        (
            "clip",
            preprocess::CLIP_MEAN,
            preprocess::CLIP_STD,
            InputRange::Unit,
        ),
        ("half", preprocess::HALF, preprocess::HALF, InputRange::Unit),
        (
            "imagenet_x255_div255",
            preprocess::IMAGENET_MEAN,
            preprocess::IMAGENET_STD,
            InputRange::Times255Div255,
        ),
        (
            "imagenet_x255_div255",
            preprocess::IMAGENET_MEAN,
            preprocess::IMAGENET_STD,
            InputRange::Times255Div255IfMaxAbove2,
        ),
    ];
    for (key, mean, std, range) in cases {
        let p = Preprocess {
            resize: None,
            crop: None,
            crop_offset: Default::default(),
            range,
            mean,
            std,
        };
        let mut got = Vec::new();
        p.apply_into(&crop, &mut got).unwrap();
        let want: Vec<f32> = f
            .tensor(&format!("normalized.{key}"))
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let err = got
            .iter()
            .zip(&want)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        println!("normalized.{key} ({range:?}): max abs error {err:.3e}");
        assert!(err <= 1e-6, "normalized.{key}: {err}");
    }
}

// ---------------------------------------------------------------- video PVRs
//
// Fixtures from scripts/fixtures/make_video_fixtures.py (HF transformers): for
// each model, a tiny config with every parameter random, stored in the hub's
// layout as the checkpoint pvrkit loads, with the reference outputs; and the
// full-size config on closed-form weights (keyed by the hub's names).

use pvrkit::encoders::registry::{Arch, Entry};
use pvrkit::encoders::timesformer::TimesformerConfig;
use pvrkit::encoders::videomae::VideoMaeConfig;
use pvrkit::encoders::vivit::VivitConfig;

/// The tiny configs of the script: 32-px frames, 8-px patches, 4 frames,
/// width 48, 2 layers, 4 heads, MLP 96.
fn tiny_video_arch(id: &str) -> Arch {
    match id {
        "timesformer-k400" => Arch::Timesformer(TimesformerConfig {
            image: 32,
            patch: 8,
            frames: 4,
            dim: 48,
            depth: 2,
            heads: 4,
            mlp: 96,
            ..TimesformerConfig::base_k400()
        }),
        "videomae-k400" => Arch::Videomae(VideoMaeConfig {
            image: 32,
            patch: 8,
            frames: 4,
            dim: 48,
            depth: 2,
            heads: 4,
            mlp: 96,
            ..VideoMaeConfig::base_k400()
        }),
        "vivit-k400" => Arch::Vivit(VivitConfig {
            image: 32,
            patch: 8,
            frames: 4,
            dim: 48,
            depth: 2,
            heads: 4,
            mlp: 96,
            ..VivitConfig::base_k400()
        }),
        other => panic!("{other} is not a video PVR"),
    }
}

/// `[B, T, 3, H, W]` clips → (the PVR's feature, HF's `last_hidden_state`),
/// through the CPU fast path where the model has one, or in candle ops only.
fn video_forward_on(
    arch: &Arch,
    w: &BTreeMap<String, Tensor>,
    x: &Tensor,
    candle_only: bool,
) -> (Tensor, Tensor) {
    let cpu = pvrkit::encoders::Placement::cpu();
    let run = || -> candle_core::Result<(Tensor, Tensor)> {
        match arch {
            Arch::Timesformer(c) => {
                let m = c.build(w, &cpu)?;
                let m = if candle_only {
                    m.without_fast_path()
                } else {
                    m
                };
                Ok((m.forward(x)?, m.last_hidden_state(x)?))
            }
            Arch::Videomae(c) => {
                let m = c.build(w, &cpu)?;
                let m = if candle_only {
                    m.without_fast_path()
                } else {
                    m
                };
                Ok((m.forward(x)?, m.last_hidden_state(x)?))
            }
            Arch::Vivit(c) => {
                let m = c.build(w, &cpu)?;
                let m = if candle_only {
                    m.without_fast_path()
                } else {
                    m
                };
                Ok((m.forward(x)?, m.last_hidden_state(x)?))
            }
            _ => panic!("not a video architecture"),
        }
    };
    run().unwrap()
}

fn video_forward(arch: &Arch, w: &BTreeMap<String, Tensor>, x: &Tensor) -> (Tensor, Tensor) {
    video_forward_on(arch, w, x, false)
}

/// The hub checkpoint of the tiny config, read as `pvrkit` reads a weights file.
fn tiny_video_weights(id: &str, file: &str) -> (Entry, BTreeMap<String, Tensor>) {
    let entry = Entry {
        arch: tiny_video_arch(id),
        ..registry::entry(id).unwrap()
    };
    let w = pvrkit::encoders::read_weights(&entry, &fixture_path(&format!("video/{file}")))
        .unwrap_or_else(|e| panic!("{id}: {e}"));
    check_names(id, &entry.arch.family().expected(), &w);
    (entry, w)
}

fn tiny_video_parity(id: &str, model: &str) {
    let (entry, w) = tiny_video_weights(id, &format!("{model}_tiny.safetensors"));
    let f = Fixture::open(&format!("video/{model}_tiny_reference.safetensors"));
    let x = f.tensor("pixel_values");
    let (output, hidden) = video_forward(&entry.arch, &w, x);
    assert_close(&format!("{model} tiny"), &output, f.tensor("output"), 1e-4);
    assert_close(
        &format!("{model} tiny last_hidden_state"),
        &hidden,
        f.tensor("last_hidden_state"),
        1e-4,
    );
    // The candle-ops path (a GPU's) computes the same.
    let (candle, _) = video_forward_on(&entry.arch, &w, x, true);
    assert_close(
        &format!("{model} tiny, candle ops"),
        &candle,
        f.tensor("output"),
        1e-4,
    );
    // Frames in another order give another feature: the model sees their order.
    let reversed = x.flip(&[1]).unwrap();
    let (flipped, _) = video_forward(&entry.arch, &w, &reversed);
    let (err, scale) = errors(&flipped, f.tensor("output"));
    assert!(
        err > 1e-3 * scale,
        "{model}: reversed frames give the same feature"
    );
}

fn full_video_parity(id: &str, model: &str) {
    let f = Fixture::open(&format!("video/{model}_full.safetensors"));
    let entry = registry::entry(id).unwrap();
    let (w, normalised) = entry
        .layout
        .unwrap()
        .normalise(String::new(), f.weights())
        .unwrap();
    assert!(
        normalised
            .dropped
            .iter()
            .all(|k| k.starts_with("classifier.")),
        "{:?}",
        normalised.dropped
    );
    check_names(id, &entry.arch.family().expected(), &w);
    let frames = entry.arch.family().window();
    let x = model_input(frames, 224)
        .reshape((1, frames, 3, 224, 224))
        .unwrap();
    let (output, hidden) = video_forward(&entry.arch, &w, &x);
    assert_close(
        &format!("{model} full size"),
        &output,
        f.tensor("output"),
        1e-4,
    );
    assert_close(
        &format!("{model} full size, tokens 0-3"),
        &hidden.narrow(1, 0, 4).unwrap(),
        f.tensor("tokens0to3"),
        1e-4,
    );
}

#[test]
fn timesformer_matches_transformers() {
    tiny_video_parity("timesformer-k400", "timesformer");
    full_video_parity("timesformer-k400", "timesformer");
}

#[test]
fn videomae_matches_transformers() {
    tiny_video_parity("videomae-k400", "videomae");
    full_video_parity("videomae-k400", "videomae");
}

#[test]
fn vivit_matches_transformers() {
    tiny_video_parity("vivit-k400", "vivit");
    // The hub's other format: pytorch_model.bin (a torch zip).
    let (entry, bin) = tiny_video_weights("vivit-k400", "vivit_tiny_pytorch_model.bin");
    let (_, safetensors) = tiny_video_weights("vivit-k400", "vivit_tiny.safetensors");
    assert_eq!(bin.len(), safetensors.len());
    let f = Fixture::open("video/vivit_tiny_reference.safetensors");
    let (output, _) = video_forward(&entry.arch, &bin, f.tensor("pixel_values"));
    assert_close("vivit tiny from .bin", &output, f.tensor("output"), 1e-4);
    full_video_parity("vivit-k400", "vivit");
}

/// Each video PVR's preprocessing against its hub processor (the PIL one):
/// ViViT's rescale with offset, then mean = std = 0.5, gives [-3, 1].
#[test]
fn video_preprocessing_matches_the_hub_processors() {
    let f = Fixture::open("video/video_preprocess.safetensors");
    for (id, model) in [
        ("timesformer-k400", "timesformer"),
        ("videomae-k400", "videomae"),
        ("vivit-k400", "vivit"),
    ] {
        let pre = registry::entry(id).unwrap().preprocess.unwrap();
        for i in 0..3 {
            let frame = f.tensor(&format!("frames.{i}"));
            let (h, w, _) = frame.dims3().unwrap();
            let image = RgbImage {
                width: w as u32,
                height: h as u32,
                data: frame.flatten_all().unwrap().to_vec1::<u8>().unwrap(),
            };
            let mut out = Vec::new();
            assert_eq!(pre.apply_into(&image, &mut out).unwrap(), (224, 224));
            let got = Tensor::from_vec(out, (3, 224, 224), &Device::Cpu).unwrap();
            let (got, want) = match f.tensors.get(&format!("{model}.slow.{i}")) {
                Some(whole) => (got, whole.clone()),
                None => (
                    got.narrow(1, 104, 16).unwrap(),
                    f.tensor(&format!("{model}.slow.{i}.rows104to120")).clone(),
                ),
            };
            let (err, _) = errors(&got, &want);
            assert!(err <= 1e-6, "{model} frame {i}: max abs error {err}");
        }
    }
}

#[test]
fn a_video_checkpoint_of_another_model_or_frame_count_and_frames_of_another_size_are_refused() {
    let file = fixture_path("video/timesformer_tiny.safetensors");
    // ViViT's names are not TimeSformer's.
    let vivit = Entry {
        arch: tiny_video_arch("vivit-k400"),
        ..registry::entry("vivit-k400").unwrap()
    };
    let error = pvrkit::encoders::read_weights(&vivit, &file)
        .unwrap_err()
        .to_string();
    assert!(
        error.contains("timesformer_tiny.safetensors") && error.contains("missing"),
        "{error}"
    );
    // A TimeSformer of 8 frames refuses the 4-frame checkpoint's time embeddings.
    let Arch::Timesformer(tiny) = tiny_video_arch("timesformer-k400") else {
        unreachable!()
    };
    let eight = Entry {
        arch: Arch::Timesformer(TimesformerConfig {
            frames: 8,
            ..tiny.clone()
        }),
        ..registry::entry("timesformer-k400").unwrap()
    };
    let error = pvrkit::encoders::read_weights(&eight, &file)
        .unwrap_err()
        .to_string();
    assert!(
        error.contains("embeddings.time_embeddings: expected [1, 8, 48], found [1, 4, 48]"),
        "{error}"
    );
    // Clips of another frame count or size are an error, not a panic.
    let (_, w) = tiny_video_weights("timesformer-k400", "timesformer_tiny.safetensors");
    let model = tiny.build(&w, &pvrkit::encoders::Placement::cpu()).unwrap();
    for dims in [(1, 3, 3, 32, 32), (1, 4, 3, 40, 40)] {
        let x = Tensor::zeros(dims, candle_core::DType::F32, &Device::Cpu).unwrap();
        let error = model.forward(&x).unwrap_err().to_string();
        assert!(
            error.contains("expected clips of [B, 4, 3, 32, 32]"),
            "{error}"
        );
    }
}

/// The GPU's path on the CPU: each family's model in candle ops at f16 (what
/// `encode --dtype` runs on a GPU; candle's CPU kernels have no bf16 matmul,
/// so bf16 is checked on a GPU by scripts/gpu_check.sh), against the
/// reference output. f32 on the CPU is checked to 1e-4 by the tests above.
#[test]
fn every_family_at_f16_stays_near_the_reference() {
    use pvrkit::encoders::{Placement, Precision};
    let at = Placement::new(Device::Cpu, Precision::F16).unwrap();
    let low = |x: &Tensor| x.to_dtype(candle_core::DType::F16).unwrap();
    let high = |y: Tensor| y.to_dtype(candle_core::DType::F32).unwrap();
    // f16 keeps 11 bits of mantissa: over a network's depth the error grows
    // to a few tenths of a percent of the output's scale.
    let bound = 2e-2;

    let f = Fixture::open("resnet18.safetensors");
    let w: BTreeMap<String, Tensor> = f
        .weights()
        .into_iter()
        .filter(|(k, _)| !k.starts_with("fc."))
        .collect();
    let x = model_input(1, 224);
    let want = f.tensor("output").narrow(0, 0, 1).unwrap();
    let model = ResNet::new(&ResNetConfig::resnet18(), &w, &at).unwrap();
    assert_close(
        "resnet18 at f16",
        &high(model.forward(&low(&x)).unwrap()),
        &want,
        bound,
    );

    let f = Fixture::open("vit_b16.safetensors");
    let want = f.tensor("output").narrow(0, 0, 1).unwrap();
    let model = VitConfig::base16().build(&f.weights(), &at).unwrap();
    assert_close(
        "vit_b16 at f16",
        &high(model.forward(&low(&x)).unwrap()),
        &want,
        bound,
    );

    let f = Fixture::open("clip_b16.safetensors");
    let layout = registry::entry("clip-vitb16-openai")
        .unwrap()
        .layout
        .unwrap();
    let (w, _) = layout.normalise(String::new(), f.weights()).unwrap();
    let want = f.tensor("output").narrow(0, 0, 1).unwrap();
    let model = ClipConfig::base16().build(&w, &at).unwrap();
    assert_close(
        "clip_b16 at f16",
        &high(model.forward(&low(&x)).unwrap()),
        &want,
        bound,
    );

    for (id, model) in [
        ("timesformer-k400", "timesformer"),
        ("videomae-k400", "videomae"),
        ("vivit-k400", "vivit"),
    ] {
        let (entry, w) = tiny_video_weights(id, &format!("{model}_tiny.safetensors"));
        let f = Fixture::open(&format!("video/{model}_tiny_reference.safetensors"));
        let x = low(f.tensor("pixel_values"));
        let got = match &entry.arch {
            Arch::Timesformer(c) => c.build(&w, &at).and_then(|m| m.forward(&x)),
            Arch::Videomae(c) => c.build(&w, &at).and_then(|m| m.forward(&x)),
            Arch::Vivit(c) => c.build(&w, &at).and_then(|m| m.forward(&x)),
            _ => unreachable!("video families only"),
        };
        let got = high(got.unwrap());
        assert_close(
            &format!("{model} tiny at f16"),
            &got,
            f.tensor("output"),
            bound,
        );
    }
}
