//! Key handling of each published checkpoint layout, on tiny committed files
//! made by scripts/fixtures/make_encoder_fixtures.py: reduced-width models whose
//! tensors hold closed-form values of their *canonical* names, stored under the
//! authors' nesting and prefixes, with the heads and decoders they ship. After
//! normalisation every tensor must sit under the right canonical name.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use pvrkit::encoders::checkpoint::Checkpoint;
use pvrkit::encoders::clip::ClipConfig;
use pvrkit::encoders::closed_form;
use pvrkit::encoders::registry::{self, Arch, Entry};
use pvrkit::encoders::resnet::ResNetConfig;
use pvrkit::encoders::vit::{PosResize, VitConfig};
use pvrkit::encoders::{self, RgbImage};
use pvrkit::Error;

fn file(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/encoders/checkpoints")
        .join(name)
}

fn tiny_resnet(fc: Option<usize>) -> ResNetConfig {
    ResNetConfig {
        bottleneck: true,
        blocks: [1, 1, 1, 1],
        stem: 4,
        planes: [2, 4, 8, 16],
        fc,
    }
}

fn tiny_vit(layer_scale: bool, pos_grid: usize) -> VitConfig {
    VitConfig {
        image: 16,
        patch: 4,
        dim: 16,
        depth: 1,
        heads: 2,
        mlp: 64,
        layer_scale,
        eps: 1e-6,
        pos_grid,
        pos_resize: if pos_grid == 4 {
            PosResize::None
        } else {
            PosResize::Dinov2Hub
        },
    }
}

fn tiny_clip() -> ClipConfig {
    ClipConfig {
        image: 16,
        patch: 4,
        dim: 16,
        depth: 1,
        heads: 2,
        mlp: 64,
        proj_dim: 8,
        quick_gelu: true,
    }
}

/// The registry entry of `id` with its architecture shrunk to the tiny fixture's.
fn tiny_entry(id: &str) -> Entry {
    let entry = registry::entry(id).unwrap();
    let arch = match &entry.arch {
        Arch::Resnet(c) => Arch::Resnet(tiny_resnet(c.fc.map(|_| 32))),
        Arch::Vit(c) => Arch::Vit(if c.layer_scale {
            tiny_vit(true, 7)
        } else {
            tiny_vit(false, 4)
        }),
        Arch::Clip(c) => Arch::Clip(ClipConfig {
            quick_gelu: c.quick_gelu,
            ..tiny_clip()
        }),
        Arch::Pixels(c) => Arch::Pixels(c.clone()),
        // The video checkpoints' layouts are checked with their parity
        // fixtures (tests/encoders_parity.rs).
        video @ (Arch::Timesformer(_) | Arch::Videomae(_) | Arch::Vivit(_)) => video.clone(),
    };
    Entry { arch, ..entry }
}

fn values(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1().unwrap()
}

/// Loads `file` as `id` and checks each tensor holds its canonical name's closed form.
fn check_layout(id: &str, name: &str) -> BTreeMap<String, Tensor> {
    let entry = tiny_entry(id);
    let tensors = encoders::read_weights(&entry, &file(name))
        .unwrap_or_else(|e| panic!("{id} from {name}: {e}"));
    assert_eq!(tensors.len(), entry.arch.family().expected().len(), "{id}");
    for (key, t) in &tensors {
        assert_eq!(
            values(t),
            closed_form::values(key, t.dims()),
            "{id}: tensor under {key} is not {key}'s"
        );
    }
    // The reduced model builds and runs on its normalised weights.
    let encoder = encoders::build(&entry, &tensors, &pvrkit::encoders::Placement::cpu()).unwrap();
    let frame = RgbImage {
        width: 40,
        height: 30,
        data: (0..40 * 30 * 3).map(|i| (i * 7 % 251) as u8).collect(),
    };
    if let Arch::Resnet(_) = entry.arch {
        let out = encoder.encode(&[frame.clone(), frame]).unwrap();
        assert_eq!(out.len(), 2 * encoder.feature_dim());
        assert!(out.iter().all(|v| v.is_finite()));
        assert_eq!(
            out[..encoder.feature_dim()],
            out[encoder.feature_dim()..],
            "batch members are independent"
        );
    }
    tensors
}

#[test]
fn mocov2_keeps_encoder_q_without_its_mlp_head() {
    check_layout("mocov2-resnet50", "mocov2-resnet50.pth");
}

#[test]
fn densecl_reads_its_state_dict() {
    check_layout("densecl-resnet50", "densecl-resnet50.pth");
}

#[test]
fn swav_strips_module_and_drops_projection_and_prototypes() {
    check_layout("swav-resnet50", "swav-resnet50.pth");
}

#[test]
fn vicregl_is_a_bare_torchvision_state_dict() {
    check_layout("vicregl-resnet50", "vicregl-resnet50.pth");
}

#[test]
fn vfs_maps_mmaction_names_to_torchvision() {
    check_layout("vfs-resnet50", "vfs-resnet50.pth");
}

#[test]
fn vip_keeps_its_fc() {
    let t = check_layout("vip-resnet50", "vip-resnet50.pth");
    assert!(t.contains_key("fc.weight"));
}

#[test]
fn r3m_drops_the_language_heads() {
    check_layout("r3m-resnet50", "r3m-resnet50.pth");
}

#[test]
fn mae_and_vc1_drop_decoder_and_mask_token() {
    check_layout("mae-vitb16", "mae-vitb16.pth");
    check_layout("vc1-vitb16", "vc1-vitb16.pth");
}

#[test]
fn dino_reads_pth_and_safetensors_alike() {
    let a = check_layout("dino-vitb16", "dino-vitb16.pth");
    let b = check_layout("dino-vitb16", "dino-vitb16.safetensors");
    assert_eq!(a.keys().collect::<Vec<_>>(), b.keys().collect::<Vec<_>>());
}

#[test]
fn ibot_reads_state_dict_and_drops_its_head() {
    check_layout("ibot-vitb16-in1k", "ibot-vitb16-in1k.pth");
}

#[test]
fn ibot_22k_reads_the_student_backbone_or_the_full_checkpoints_student() {
    // The published backbone (s) file, with its MIM token and head.
    check_layout("ibot-vitb16", "ibot-vitb16.pth");
    // The full checkpoint: ['student'] under DDP names; its teacher holds other values.
    check_layout("ibot-vitb16", "ibot-vitb16.full.pth");
}

#[test]
fn dinov2_keeps_layer_scale_and_resizes_its_pos_embed() {
    let entry = tiny_entry("dinov2-vitb14");
    let t = check_layout("dinov2-vitb14", "dinov2-vitb14.pth");
    assert_eq!(t["pos_embed"].dims(), &[1, 50, 16]);
    let Arch::Vit(config) = &entry.arch else {
        unreachable!()
    };
    // 7x7 → 4x4 at build time; the model runs on 16-px inputs.
    let model = config
        .build(&t, &pvrkit::encoders::Placement::cpu())
        .unwrap();
    let x = Tensor::zeros((1, 3, 16, 16), candle_core::DType::F32, &Device::Cpu).unwrap();
    assert_eq!(model.forward(&x).unwrap().dims(), &[1, 16]);
}

#[test]
fn timm_vit_drops_the_classifier() {
    check_layout("vit-vitb16-in1k", "vit-vitb16-in1k.pth");
    // The IN-21k checkpoint as the HF hub ships it, with its 21843-way head.
    check_layout("vit-vitb16", "vit-vitb16.safetensors");
}

#[test]
fn clip_reads_openai_layout_and_drops_the_text_tower() {
    check_layout(
        "clip-vitb16-openai",
        "clip-vitb16-openai.openai.safetensors",
    );
}

#[test]
fn openclip_reads_its_hub_file_and_its_training_checkpoint() {
    check_layout("clip-vitb16", "clip-vitb16.openclip.safetensors");
    // train.py's {'state_dict': module.visual.*, ...}.
    check_layout("clip-vitb16", "clip-vitb16.train.pt");
}

#[test]
fn clip_maps_hf_names_concatenating_qkv_and_transposing_proj() {
    let entry = tiny_entry("clip-vitb16-openai");
    let t = encoders::read_weights(&entry, &file("clip-vitb16-openai.hf.safetensors")).unwrap();
    let hf = |n: &str, s: &[usize]| closed_form::values(n, s);
    let mut qkv = Vec::new();
    for p in ["q_proj", "k_proj", "v_proj"] {
        qkv.extend(hf(
            &format!("vision_model.encoder.layers.0.self_attn.{p}.weight"),
            &[16, 16],
        ));
    }
    assert_eq!(
        values(&t["transformer.resblocks.0.attn.in_proj_weight"]),
        qkv
    );
    let proj = hf("visual_projection.weight", &[8, 16]);
    let got = values(&t["proj"]);
    for i in 0..16 {
        for j in 0..8 {
            assert_eq!(got[i * 8 + j], proj[j * 16 + i]);
        }
    }
    assert_eq!(
        values(&t["ln_pre.weight"]),
        hf("vision_model.pre_layrnorm.weight", &[16])
    );
    assert_eq!(
        values(&t["transformer.resblocks.0.mlp.c_fc.bias"]),
        hf("vision_model.encoder.layers.0.mlp.fc1.bias", &[64])
    );
}

fn error_text(result: pvrkit::Result<impl Sized>) -> String {
    match result {
        Ok(_) => panic!("expected an error"),
        Err(e) => e.to_string(),
    }
}

#[test]
fn a_missing_key_is_named_with_its_expected_shape() {
    let msg = error_text(encoders::read_weights(
        &tiny_entry("densecl-resnet50"),
        &file("missing-key-resnet50.pth"),
    ));
    assert!(msg.contains("1 missing"), "{msg}");
    assert!(msg.contains("layer2.0.bn2.running_var [4]"), "{msg}");
    assert!(msg.contains("densecl-resnet50"), "{msg}");
}

#[test]
fn a_misshapen_key_names_expected_and_found_shapes() {
    let msg = error_text(encoders::read_weights(
        &tiny_entry("densecl-resnet50"),
        &file("misshapen-key-resnet50.pth"),
    ));
    assert!(
        msg.contains("layer3.0.conv2.weight: expected [8, 8, 3, 3], found [8, 8, 1, 3]"),
        "{msg}"
    );
}

#[test]
fn weights_of_another_layout_are_refused_with_what_was_found() {
    // A VIP file read as R3M: no 'r3m' dict.
    let msg = error_text(encoders::read_weights(
        &tiny_entry("r3m-resnet50"),
        &file("vip-resnet50.pth"),
    ));
    assert!(msg.contains("no state dict at \"r3m\""), "{msg}");
    assert!(msg.contains("vip ("), "{msg}");
    // A ViT file read as a ResNet: every key unexpected, every expected one missing.
    let msg = error_text(encoders::read_weights(
        &tiny_entry("vicregl-resnet50"),
        &file("dino-vitb16.pth"),
    ));
    assert!(
        msg.contains("missing")
            && msg.contains("unexpected")
            && msg.contains("blocks.0.attn.qkv.weight"),
        "{msg}"
    );
}

#[test]
fn legacy_and_torchscript_files_point_to_the_converter() {
    let msg = error_text(Checkpoint::open(&file("legacy-format.pth.tar")));
    assert!(
        msg.contains("legacy") && msg.contains("pvrkit pvr convert"),
        "{msg}"
    );
    let msg = error_text(Checkpoint::open(&file("torchscript.pt")));
    assert!(
        msg.contains("TorchScript") && msg.contains("pvrkit pvr convert"),
        "{msg}"
    );
}

#[test]
fn nestings_are_listed() {
    let c = Checkpoint::open(&file("mocov2-resnet50.pth")).unwrap();
    let nestings = c.nestings();
    assert!(
        nestings.iter().any(|(n, k)| n == "state_dict" && *k > 50),
        "{nestings:?}"
    );
}

#[test]
fn unknown_ids_list_the_valid_ones() {
    let msg = error_text(encoders::load(
        "resnet-9000",
        None,
        &pvrkit::encoders::Placement::cpu(),
    ));
    assert!(
        msg.contains("resnet-9000")
            && msg.contains("mocov2-resnet50")
            && msg.contains("clip-vitb16"),
        "{msg}"
    );
}

#[test]
fn missing_weights_say_where_we_looked_and_where_authors_publish() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("nope.pth");
    let msg = error_text(encoders::load(
        "mae-vitb16",
        Some(&missing),
        &pvrkit::encoders::Placement::cpu(),
    ));
    assert!(msg.contains("nope.pth"), "{msg}");
    let candidates = encoders::weight_candidates("mae-vitb16", Some(dir.path()));
    // <id>.safetensors, .pth, .pt and .bin (the Hugging Face hub's pytorch_model.bin).
    assert_eq!(candidates.len(), 4);
    assert!(encoders::find_weights("mae-vitb16", Some(dir.path())).is_none());
    std::fs::copy(file("mae-vitb16.pth"), dir.path().join("mae-vitb16.pth")).unwrap();
    assert_eq!(
        encoders::find_weights("mae-vitb16", Some(dir.path())),
        Some(dir.path().join("mae-vitb16.pth"))
    );
}

#[test]
fn a_full_size_pvr_refuses_tiny_weights_naming_shapes() {
    let entry = registry::entry("mae-vitb16").unwrap();
    let msg = error_text(encoders::read_weights(&entry, &file("mae-vitb16.pth")));
    assert!(
        msg.contains("cls_token: expected [1, 1, 768], found [1, 1, 16]"),
        "{msg}"
    );
}

#[test]
fn baselines_need_no_files_and_are_deterministic() {
    let frames: Vec<RgbImage> = (0..3)
        .map(|k| RgbImage {
            width: 64,
            height: 48,
            data: (0..64 * 48 * 3)
                .map(|i| ((i * (k + 3)) % 256) as u8)
                .collect(),
        })
        .collect();
    for (id, dim) in [("pixels", 3072), ("random-resnet18", 512)] {
        let a = encoders::load(id, None, &pvrkit::encoders::Placement::cpu()).unwrap();
        assert_eq!(a.encoder.feature_dim(), dim);
        assert!(a.weights_sha256.is_none() && a.weights_path.is_none());
        assert_eq!(a.preprocessing["pvr"], id);
        let x = a.encoder.encode(&frames).unwrap();
        assert_eq!(x.len(), 3 * dim);
        assert!(x.iter().all(|v| v.is_finite()));
        let b = encoders::load(id, None, &pvrkit::encoders::Placement::cpu()).unwrap();
        assert_eq!(
            x,
            b.encoder.encode(&frames).unwrap(),
            "{id} is deterministic"
        );
        // One frame alone encodes as it does in a batch.
        let single = a.encoder.encode(&frames[1..2]).unwrap();
        let (lo, hi) = (dim, 2 * dim);
        let err = single
            .iter()
            .zip(&x[lo..hi])
            .map(|(p, q)| (p - q).abs())
            .fold(0f32, f32::max);
        assert!(err < 1e-4, "{id}: batch vs single {err}");
    }
    let msg = error_text(encoders::load(
        "pixels",
        Some(Path::new("w.pth")),
        &pvrkit::encoders::Placement::cpu(),
    ));
    assert!(msg.contains("takes no weights"), "{msg}");
}

#[test]
fn every_table_entry_says_where_its_weights_are_published() {
    let ids = encoders::ids();
    // Three weight-free baselines, Table I's 14, three other checkpoints of
    // Table I methods and Table III's three video PVRs.
    assert_eq!(ids.len(), 23);
    for also in [
        "ibot-vitb16-in1k",
        "clip-vitb16-openai",
        "vit-vitb16-in1k",
        "timesformer-k400",
        "videomae-k400",
        "vivit-k400",
    ] {
        assert!(ids.contains(&also), "{also}");
    }
    for entry in registry::entries() {
        match entry.weights {
            registry::Weights::File { published } => {
                assert!(!published.is_empty());
                assert!(
                    entry.layout.is_some() && entry.preprocess.is_some(),
                    "{}",
                    entry.id
                );
            }
            _ => assert!(["pixels", "pixels16", "random-resnet18"].contains(&entry.id)),
        }
    }
    assert!(matches!(
        encoders::entry("nope"),
        Err(Error::UnknownPvr { .. })
    ));
}
