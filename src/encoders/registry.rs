//! The PVR zoo (the paper's Table I plus two baselines that need no weights):
//! for each id, its architecture, preprocessing, the checkpoint layout its
//! authors publish and where they publish it. Each layout was checked against
//! the authors' public loading code; the `source` lines say where.

use serde::Serialize;

use super::checkpoint::{Layout, Rename};
use super::clip::ClipConfig;
use super::pixels::PixelsConfig;
use super::preprocess::{
    CropOffset, InputRange, Interpolation, Preprocess, CLIP_MEAN, CLIP_STD, HALF, IMAGENET_MEAN,
    IMAGENET_STD, KINETICS_MEAN, KINETICS_STD, SWAV_STD,
};
use super::resnet::ResNetConfig;
use super::timesformer::TimesformerConfig;
use super::videomae::VideoMaeConfig;
use super::vit::VitConfig;
use super::vivit::VivitConfig;
use super::Family;

/// The model families, one variant each: an entry's `arch` is its family's
/// config. Serialised (in `pvr list --json`, and in [`super::describe`], hence
/// the cache key) as the config's fields with the family's name under `kind`.
/// A new family is one variant here and its arm in [`Arch::family`].
#[derive(Clone, Debug, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Arch {
    Pixels(PixelsConfig),
    Resnet(ResNetConfig),
    Vit(VitConfig),
    Clip(ClipConfig),
    Timesformer(TimesformerConfig),
    Videomae(VideoMaeConfig),
    Vivit(VivitConfig),
}

impl Arch {
    /// The family, with everything the rest of the crate asks of an architecture.
    pub fn family(&self) -> &dyn Family {
        match self {
            Arch::Pixels(c) => c,
            Arch::Resnet(c) => c,
            Arch::Vit(c) => c,
            Arch::Clip(c) => c,
            Arch::Timesformer(c) => c,
            Arch::Videomae(c) => c,
            Arch::Vivit(c) => c,
        }
    }
}

/// The PVR subgroups the paper fits separately in Figs. 4 and 6.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Subgroup {
    /// ViT backbones (CLIP's image tower included).
    Vit,
    /// ResNets trained on still images.
    Resnet,
    /// ResNets trained with a temporal objective on video: R3M, VIP, VFS.
    TemporalResnet,
}

impl Subgroup {
    pub const ALL: [Subgroup; 3] = [Subgroup::Vit, Subgroup::Resnet, Subgroup::TemporalResnet];

    pub fn label(self) -> &'static str {
        match self {
            Subgroup::Vit => "ViT-based",
            Subgroup::Resnet => "ResNet-based",
            Subgroup::TemporalResnet => "temporal ResNets",
        }
    }
}

/// What a PVR is to the paper's analyses: its main experiment is over Table
/// I's image PVRs; the video PVRs are Table III's experiment of their own.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Role {
    /// A single-frame PVR of Table I (or another checkpoint of one of its methods).
    TableI,
    /// A single-frame encoder outside Table I: a weight-free baseline, or an
    /// id the zoo does not know.
    Baseline,
    /// A video PVR: each feature sees a buffer of several frames (Table III).
    Video,
}

impl Role {
    /// The role of PVR `id`; an id the zoo lacks is a [`Role::Baseline`].
    pub fn of(id: &str) -> Role {
        entry(id).map_or(Role::Baseline, |entry| entry.role())
    }
}

/// Where an entry's weights come from.
#[derive(Clone, Debug, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Weights {
    /// None needed.
    None,
    /// Built in from the project's seeded RNG.
    Seeded { seed: u64 },
    /// A local file in the published layout; `published` says where its authors put it.
    File { published: &'static str },
}

#[derive(Clone, Debug, Serialize)]
pub struct Entry {
    pub id: &'static str,
    /// The method and its authors' repository.
    pub method: &'static str,
    /// Table I's training objective.
    pub objective: &'static str,
    /// What the loaded checkpoint was trained on (and Table I's, where it differs).
    pub data: &'static str,
    pub arch: Arch,
    /// The paper's subgroup for its correlation fits (Figs. 4, 6); `None` for the baselines.
    pub subgroup: Option<Subgroup>,
    pub preprocess: Option<Preprocess>,
    pub layout: Option<Layout>,
    pub weights: Weights,
    /// Which public code the layout and preprocessing were checked against, and choices made.
    pub source: &'static str,
}

const fn imagenet_bilinear() -> Preprocess {
    Preprocess::resize_crop(
        256,
        Interpolation::Bilinear,
        224,
        IMAGENET_MEAN,
        IMAGENET_STD,
    )
}

const fn imagenet_bicubic() -> Preprocess {
    Preprocess::resize_crop(
        256,
        Interpolation::Bicubic,
        224,
        IMAGENET_MEAN,
        IMAGENET_STD,
    )
}

const fn resnet50_with_fc(fc: usize) -> ResNetConfig {
    ResNetConfig {
        fc: Some(fc),
        ..ResNetConfig::resnet50()
    }
}

/// Hugging Face's video image processors (`VideoMAEImageProcessor`,
/// `VivitImageProcessor`, PIL): shortest edge `side`, bilinear, center crop 224
/// from `margin // 2`.
const fn hf_video(side: u32, mean: [f32; 3], std: [f32; 3]) -> Preprocess {
    Preprocess {
        crop_offset: CropOffset::Floor,
        ..Preprocess::resize_crop(side, Interpolation::Bilinear, 224, mean, std)
    }
}

/// The Hugging Face video checkpoints: the backbone under the model's prefix,
/// the classification head dropped.
const VIDEO_HF_TIMESFORMER: Layout = Layout {
    strip: &["timesformer."],
    drop: &["classifier."],
    ..PLAIN
};
const VIDEO_HF_VIDEOMAE: Layout = Layout {
    strip: &["videomae."],
    drop: &["classifier."],
    ..PLAIN
};
const VIDEO_HF_VIVIT: Layout = Layout {
    strip: &["vivit."],
    drop: &["classifier."],
    ..PLAIN
};

const PLAIN: Layout = Layout {
    nesting: &[""],
    select: &[],
    strip: &[],
    drop: &[],
    rename: Rename::None,
};

impl Entry {
    pub fn role(&self) -> Role {
        if self.arch.family().window() > 1 {
            Role::Video
        } else if self.subgroup.is_some() {
            Role::TableI
        } else {
            Role::Baseline
        }
    }
}

/// Every entry, in Table I order after the weight-free baselines; where the zoo
/// has a second checkpoint of a Table I method (`-in1k`, `-openai`), it follows
/// the paper's.
pub fn entries() -> Vec<Entry> {
    vec![
        Entry {
            id: "pixels",
            subgroup: None,
            method: "downsampled frames (baseline)",
            objective: "none",
            data: "none (no weights)",
            arch: Arch::Pixels(PixelsConfig::new(32)),
            preprocess: None,
            layout: None,
            weights: Weights::None,
            source: "pvrkit's own baseline: each frame area-averaged to 32x32 RGB, (y, x, c) order, /255",
        },
        Entry {
            id: "pixels16",
            subgroup: None,
            method: "downsampled frames, coarser (baseline)",
            objective: "none",
            data: "none (no weights)",
            arch: Arch::Pixels(PixelsConfig::new(16)),
            preprocess: None,
            layout: None,
            weights: Weights::None,
            source: "pvrkit's own baseline: each frame area-averaged to 16x16 RGB, (y, x, c) order, /255 (a third weight-free PVR, so that the demo's correlations are defined)",
        },
        Entry {
            id: "random-resnet18",
            subgroup: None,
            method: "randomly initialised ResNet-18 (baseline)",
            objective: "none (random initialisation)",
            data: "none (seeded weights)",
            arch: Arch::Resnet(ResNetConfig::resnet18()),
            preprocess: Some(imagenet_bilinear()),
            layout: None,
            weights: Weights::Seeded { seed: 0 },
            source: "torchvision's init (Kaiming normal fan_out for convolutions, BN 1/0) from ChaCha8Rng seed 0, Box–Muller normals; ImageNet eval transform",
        },
        Entry {
            id: "mocov2-resnet50",
            subgroup: Some(Subgroup::Resnet),
            method: "MoCo v2 (facebookresearch/moco)",
            objective: "contrastive",
            data: "ImageNet-1K (1.2M)",
            arch: Arch::Resnet(ResNetConfig::resnet50()),
            preprocess: Some(imagenet_bilinear()),
            layout: Some(Layout {
                nesting: &["state_dict"],
                select: &["module.encoder_q."],
                drop: &["fc."],
                ..PLAIN
            }),
            weights: Weights::File {
                published: "https://dl.fbaipublicfiles.com/moco/moco_checkpoints/moco_v2_800ep/moco_v2_800ep_pretrain.pth.tar",
            },
            source: "main_lincls.py: checkpoint['state_dict'], keep module.encoder_q.* except encoder_q.fc (the MLP head), strip the prefix; val transform Resize(256) CenterCrop(224) ImageNet mean/std",
        },
        Entry {
            id: "densecl-resnet50",
            subgroup: Some(Subgroup::Resnet),
            method: "DenseCL (WXinlong/DenseCL)",
            objective: "local contrastive",
            data: "ImageNet-1K (1.2M)",
            arch: Arch::Resnet(ResNetConfig::resnet50()),
            preprocess: Some(imagenet_bilinear()),
            layout: Some(Layout {
                nesting: &["state_dict", ""],
                ..PLAIN
            }),
            weights: Weights::File {
                published: "https://huggingface.co/xinlongwang/DenseCL/resolve/main/densecl_r50_imagenet_200ep.pth",
            },
            source: "tools/extract_backbone_weights.py writes {'state_dict': torchvision names, 'author': 'DenseCL'}; ImageNet eval transform (bilinear, as torchvision ResNets)",
        },
        Entry {
            id: "swav-resnet50",
            subgroup: Some(Subgroup::Resnet),
            method: "SwAV (facebookresearch/swav)",
            objective: "clustering",
            data: "ImageNet-1K (1.2M)",
            arch: Arch::Resnet(ResNetConfig::resnet50()),
            preprocess: Some(Preprocess::resize_crop(256, Interpolation::Bilinear, 224, IMAGENET_MEAN, SWAV_STD)),
            layout: Some(Layout {
                nesting: &["", "state_dict"],
                strip: &["module."],
                drop: &["projection_head", "prototypes"],
                ..PLAIN
            }),
            weights: Weights::File {
                published: "https://dl.fbaipublicfiles.com/deepcluster/swav_800ep_pretrain.pth.tar",
            },
            source: "hubconf.py / eval_linear.py: bare state dict (or ['state_dict']), strip module., load into torchvision resnet50 with strict=False (projection_head, prototypes unused; its padding layer + padding 2 equals torchvision's padding 3); eval_linear.py normalises with std (0.228, 0.224, 0.225)",
        },
        Entry {
            id: "vicregl-resnet50",
            subgroup: Some(Subgroup::Resnet),
            method: "VICRegL, alpha 0.9 (facebookresearch/VICRegL)",
            objective: "VICReg (global + local)",
            data: "ImageNet-1K (1.2M)",
            arch: Arch::Resnet(ResNetConfig::resnet50()),
            preprocess: Some(imagenet_bilinear()),
            layout: Some(PLAIN),
            weights: Weights::File {
                published: "https://dl.fbaipublicfiles.com/vicregl/resnet50_alpha0.9.pth",
            },
            source: "hubconf.py resnet50_alpha0p9: bare backbone state dict loaded strict into resnet.py (torchvision names, no fc, global average pool); evaluate.py val transform Resize(256) CenterCrop(224) ImageNet",
        },
        Entry {
            id: "vfs-resnet50",
            subgroup: Some(Subgroup::TemporalResnet),
            method: "VFS (xvjiarui/VFS)",
            objective: "self-distillation (video)",
            data: "Kinetics-400 (240K videos)",
            arch: Arch::Resnet(ResNetConfig::resnet50()),
            preprocess: Some(imagenet_bilinear()),
            layout: Some(Layout {
                nesting: &["state_dict", ""],
                select: &["backbone."],
                rename: Rename::MmactionResnet,
                ..PLAIN
            }),
            weights: Weights::File {
                published: "https://github.com/xvjiarui/VFS/releases/download/v0.1-rc1/r50_nc_sgd_cos_100e_r5_1xNx2_k400-d7ce3ad0.pth",
            },
            source: "tools/convert_weights/convert_to_pretrained.py: ['state_dict'], keep backbone.*, mmaction2 ResNet names to torchvision (files it already converted load as they are); VFS has no image-level eval transform, so the ImageNet one (its img_norm_cfg is ImageNet mean/std)",
        },
        Entry {
            id: "vip-resnet50",
            subgroup: Some(Subgroup::TemporalResnet),
            method: "VIP (facebookresearch/vip)",
            objective: "value function",
            data: "Ego4D (5M frames)",
            arch: Arch::Resnet(resnet50_with_fc(1024)),
            preprocess: Some(Preprocess {
                range: InputRange::Times255Div255IfMaxAbove2,
                ..imagenet_bilinear()
            }),
            layout: Some(Layout {
                nesting: &["vip"],
                select: &["module.convnet."],
                ..PLAIN
            }),
            weights: Weights::File {
                published: "https://pytorch.s3.amazonaws.com/models/rl/vip/model.pt",
            },
            source: "vip/__init__.py load_vip: torch.load(model.pt)['vip'] into DataParallel(VIP): module.convnet.* with fc 2048→1024 kept; examples: Resize(256) CenterCrop(224) ToTensor, x255, model divides by 255 if max > 2 and normalises (ImageNet)",
        },
        Entry {
            id: "r3m-resnet50",
            subgroup: Some(Subgroup::TemporalResnet),
            method: "R3M (facebookresearch/r3m)",
            objective: "time contrastive + language",
            data: "Ego4D (5M frames)",
            arch: Arch::Resnet(ResNetConfig::resnet50()),
            preprocess: Some(Preprocess {
                range: InputRange::Times255Div255,
                ..imagenet_bilinear()
            }),
            layout: Some(Layout {
                nesting: &["r3m"],
                select: &["module.convnet."],
                ..PLAIN
            }),
            weights: Weights::File {
                published: "Google Drive id 1Xu0ssuG0N1zjZS54wmWzJ7-nb0-7XzbA (model.pt of r3m_50, from r3m/__init__.py load_r3m)",
            },
            source: "r3m/__init__.py load_r3m: torch.load(model.pt)['r3m'] minus lang_enc/lang_rew, module.convnet.* (fc = Identity); example.py: Resize(256) CenterCrop(224) ToTensor, x255; forward divides by 255 and normalises (ImageNet)",
        },
        Entry {
            id: "mae-vitb16",
            subgroup: Some(Subgroup::Vit),
            method: "MAE (facebookresearch/mae)",
            objective: "masked image modelling",
            data: "ImageNet-1K (1.2M)",
            arch: Arch::Vit(VitConfig::base16()),
            preprocess: Some(imagenet_bicubic()),
            layout: Some(Layout {
                nesting: &["model"],
                drop: &["decoder", "mask_token"],
                ..PLAIN
            }),
            weights: Weights::File {
                published: "https://dl.fbaipublicfiles.com/mae/pretrain/mae_pretrain_vit_base.pth",
            },
            source: "main_linprobe.py: checkpoint['model'] into models_vit (timm names), decoder and mask_token unused; val transform Resize(256, bicubic) CenterCrop(224) ImageNet; CLS token after norm (global_pool=False)",
        },
        Entry {
            id: "vc1-vitb16",
            subgroup: Some(Subgroup::Vit),
            method: "VC-1 (facebookresearch/eai-vc)",
            objective: "masked image modelling",
            data: "Ego4D + MNI (5.6M frames)",
            arch: Arch::Vit(VitConfig::base16()),
            preprocess: Some(imagenet_bicubic()),
            layout: Some(Layout {
                nesting: &["model"],
                drop: &["decoder", "mask_token"],
                ..PLAIN
            }),
            weights: Weights::File {
                published: "https://dl.fbaipublicfiles.com/eai-vc/vc1_vitb.pth",
            },
            source: "vc_models/models/vit/vit.py load_mae_encoder: torch.load()['model'] minus decoder*/mask_token, use_cls=True (CLS after norm); transforms.vit_transforms: Resize(256, bicubic) CenterCrop(224) ImageNet",
        },
        Entry {
            id: "dino-vitb16",
            subgroup: Some(Subgroup::Vit),
            method: "DINO (facebookresearch/dino)",
            objective: "self-distillation",
            data: "ImageNet-1K (1.2M)",
            arch: Arch::Vit(VitConfig::base16()),
            preprocess: Some(imagenet_bicubic()),
            layout: Some(Layout {
                nesting: &["", "teacher"],
                strip: &["module.", "backbone."],
                drop: &["head."],
                ..PLAIN
            }),
            weights: Weights::File {
                published: "https://dl.fbaipublicfiles.com/dino/dino_vitbase16_pretrain/dino_vitbase16_pretrain.pth",
            },
            source: "utils.load_pretrained_weights: bare backbone state dict (or a full checkpoint's ['teacher']), strip module. and backbone.; eval_linear.py val transform Resize(256, interpolation=3) CenterCrop(224) ImageNet; CLS after norm",
        },
        Entry {
            id: "ibot-vitb16",
            subgroup: Some(Subgroup::Vit),
            method: "iBOT (bytedance/ibot)",
            objective: "MIM + self-distillation",
            data: "ImageNet-22K (14M)",
            arch: Arch::Vit(VitConfig::base16()),
            preprocess: Some(imagenet_bicubic()),
            layout: Some(Layout {
                nesting: &["state_dict", "student"],
                strip: &["module.", "backbone."],
                drop: &["head.", "masked_embed"],
                ..PLAIN
            }),
            weights: Weights::File {
                published: "https://lf3-nlp-opensource.bytetos.com/obj/nlp-opensource/archive/2022/ibot/vitb_16_pt22k/checkpoint_student.pth (the README's IN-22K ViT-B/16 \"backbone (s)\"; the full checkpoint.pth beside it also loads, from ['student'])",
            },
            source: "README: for ImageNet-22K only the student backbone is published; extract_backbone_weights.py writes {'state_dict': backbone keys, masked_embed kept}; main_ibot.py's full checkpoint holds ['student'] with module.backbone.*; utils.load_pretrained_weights strips module./backbone. (its default checkpoint_key teacher is absent here); masked_embed (MIM token) and head unused; eval_linear.py Resize(256, interpolation=3) CenterCrop(224) ImageNet; CLS after norm (eval_linear's avgpool concatenation for ViT-B is not used)",
        },
        Entry {
            id: "ibot-vitb16-in1k",
            subgroup: Some(Subgroup::Vit),
            method: "iBOT (bytedance/ibot)",
            objective: "MIM + self-distillation",
            data: "ImageNet-1K (1.2M); Table I's is ImageNet-22K (`ibot-vitb16`)",
            arch: Arch::Vit(VitConfig::base16()),
            preprocess: Some(imagenet_bicubic()),
            layout: Some(Layout {
                nesting: &["state_dict", "teacher"],
                strip: &["module.", "backbone."],
                drop: &["head.", "masked_embed"],
                ..PLAIN
            }),
            weights: Weights::File {
                published: "https://lf3-nlp-opensource.bytetos.com/obj/nlp-opensource/archive/2022/ibot/vitb_16/checkpoint_teacher.pth",
            },
            source: "analysis/combine_ckpt.py reads the backbone file's ['state_dict']; utils.load_pretrained_weights strips module./backbone.; masked_embed (MIM token) and head unused; eval_linear.py Resize(256, interpolation=3) CenterCrop(224) ImageNet",
        },
        Entry {
            id: "dinov2-vitb14",
            subgroup: Some(Subgroup::Vit),
            method: "DINOv2 (facebookresearch/dinov2)",
            objective: "MIM + self-distillation",
            data: "LVD-142M",
            arch: Arch::Vit(VitConfig::dinov2_base14()),
            preprocess: Some(imagenet_bicubic()),
            layout: Some(Layout {
                nesting: &[""],
                drop: &["mask_token"],
                ..PLAIN
            }),
            weights: Weights::File {
                published: "https://dl.fbaipublicfiles.com/dinov2/dinov2_vitb14/dinov2_vitb14_pretrain.pth",
            },
            source: "dinov2/hub/backbones.py: bare state dict, strict, LayerScale (ls1/ls2.gamma), 518-px pos_embed resized at 224 by interpolate_pos_encoding (bicubic, offset 0.1, no antialias); data/transforms.py eval: Resize(256, bicubic) CenterCrop(224) ImageNet; x_norm_clstoken",
        },
        Entry {
            id: "vit-vitb16",
            subgroup: Some(Subgroup::Vit),
            method: "supervised ViT-B/16 (timm vit_base_patch16_224.augreg_in21k)",
            objective: "supervised",
            data: "ImageNet-21K (14M)",
            arch: Arch::Vit(VitConfig::base16()),
            preprocess: Some(Preprocess::resize_crop(248, Interpolation::Bicubic, 224, HALF, HALF)),
            layout: Some(Layout {
                nesting: &[""],
                drop: &["head."],
                ..PLAIN
            }),
            weights: Weights::File {
                published: "https://huggingface.co/timm/vit_base_patch16_224.augreg_in21k (model.safetensors)",
            },
            source: "timm vision_transformer.py: Google's augreg B_16-i21k-300ep npz converted, num_classes 21843, no pre_logits; pretrained_cfg crop_pct 0.9 (Resize(int(224/0.9)=248), bicubic), mean = std = 0.5; the 21843-way head dropped, CLS token after norm",
        },
        Entry {
            id: "vit-vitb16-in1k",
            subgroup: Some(Subgroup::Vit),
            method: "supervised ViT-B/16 (timm vit_base_patch16_224.augreg2_in21k_ft_in1k)",
            objective: "supervised",
            data: "ImageNet-21K (14M), fine-tuned on ImageNet-1K; Table I's is ImageNet-21K only (`vit-vitb16`)",
            arch: Arch::Vit(VitConfig::base16()),
            preprocess: Some(Preprocess::resize_crop(248, Interpolation::Bicubic, 224, HALF, HALF)),
            layout: Some(Layout {
                nesting: &[""],
                drop: &["head."],
                ..PLAIN
            }),
            weights: Weights::File {
                published: "https://huggingface.co/timm/vit_base_patch16_224.augreg2_in21k_ft_in1k (model.safetensors)",
            },
            source: "timm pretrained_cfg: crop_pct 0.9 (Resize(int(224/0.9)=248), bicubic), mean = std = 0.5; head dropped, CLS token after norm",
        },
        Entry {
            id: "clip-vitb16",
            subgroup: Some(Subgroup::Vit),
            method: "OpenCLIP ViT-B/16, laion2b_s34b_b88k (mlfoundations/open_clip)",
            objective: "vision-language contrastive",
            data: "LAION-2B (2B pairs)",
            arch: Arch::Clip(ClipConfig::openclip_base16()),
            preprocess: Some(Preprocess::resize_crop(224, Interpolation::Bicubic, 224, CLIP_MEAN, CLIP_STD)),
            layout: Some(Layout {
                nesting: &["", "state_dict"],
                select: &["visual.", "module.visual."],
                rename: Rename::HfClip,
                ..PLAIN
            }),
            weights: Weights::File {
                published: "https://huggingface.co/laion/CLIP-ViT-B-16-laion2B-s34B-b88K (open_clip_model.safetensors or open_clip_pytorch_model.bin)",
            },
            source: "pretrained.py: ViT-B-16 laion2b_s34b_b88k (hf_hub laion/CLIP-ViT-B-16-laion2B-s34B-b88K, no quick_gelu); model_configs/ViT-B-16.json + model.py: nn.GELU, LayerNorm eps 1e-5, visual.* names as OpenAI's, ln_post(x[:, 0]) @ proj (512-d, not normalised); factory.load_state_dict unwraps ['state_dict'] and module.; transform.py: Resize(224, bicubic, shortest side) CenterCrop(224), OpenAI mean/std; text tower dropped",
        },
        Entry {
            id: "clip-vitb16-openai",
            subgroup: Some(Subgroup::Vit),
            method: "CLIP ViT-B/16 (openai/CLIP)",
            objective: "vision-language contrastive",
            data: "OpenAI WIT (400M pairs); Table I's is LAION-2B (`clip-vitb16`)",
            arch: Arch::Clip(ClipConfig::base16()),
            preprocess: Some(Preprocess::resize_crop(224, Interpolation::Bicubic, 224, CLIP_MEAN, CLIP_STD)),
            layout: Some(Layout {
                nesting: &[""],
                select: &["visual."],
                rename: Rename::HfClip,
                ..PLAIN
            }),
            weights: Weights::File {
                published: "https://openaipublic.azureedge.net/clip/models/5806e77cd80f8b59890b7e101eabd078d9fb84e6937f9e85e4ecb61988df416f/ViT-B-16.pt (TorchScript: run `pvrkit pvr convert`), or HF openai/clip-vit-base-patch16 model.safetensors",
            },
            source: "clip/model.py VisionTransformer: ln_post(x[:, 0]) @ proj, QuickGELU, LayerNorm eps 1e-5; clip.py _transform: Resize(224, bicubic) CenterCrop(224) CLIP mean/std; text tower dropped",
        },
        Entry {
            id: "timesformer-k400",
            subgroup: None,
            method: "TimeSformer-Base (facebookresearch/TimeSformer), the Hugging Face port",
            objective: "supervised video classification (ImageNet-21K ViT initialisation)",
            data: "Kinetics-400 (240K videos)",
            arch: Arch::Timesformer(TimesformerConfig::base_k400()),
            preprocess: Some(hf_video(224, KINETICS_MEAN, KINETICS_STD)),
            layout: Some(VIDEO_HF_TIMESFORMER),
            weights: Weights::File {
                published: "https://huggingface.co/facebook/timesformer-base-finetuned-k400 (pytorch_model.bin)",
            },
            source: "transformers modeling_timesformer.py (TimesformerForVideoClassification: timesformer.* backbone, classifier dropped), divided_space_time, 8 frames, LayerNorm eps 1e-6, GELU; preprocessor_config: VideoMAEImageProcessor, shortest edge 224 bilinear, center crop 224 from margin // 2, mean 0.45 std 0.225",
        },
        Entry {
            id: "videomae-k400",
            subgroup: None,
            method: "VideoMAE-Base (MCG-NJU/VideoMAE), the Hugging Face port",
            objective: "masked video modelling, then supervised fine-tuning",
            data: "Kinetics-400 (240K videos)",
            arch: Arch::Videomae(VideoMaeConfig::base_k400()),
            preprocess: Some(hf_video(224, IMAGENET_MEAN, IMAGENET_STD)),
            layout: Some(VIDEO_HF_VIDEOMAE),
            weights: Weights::File {
                published: "https://huggingface.co/MCG-NJU/videomae-base-finetuned-kinetics (model.safetensors or pytorch_model.bin)",
            },
            source: "transformers modeling_videomae.py (VideoMAEForVideoClassification: videomae.* backbone + fc_norm, classifier dropped; the hub file's q_bias/v_bias, no key bias), 16 frames, 2x16x16 tubelets, sin/cos table, use_mean_pooling: mean of the tokens, fc_norm (eps 1e-5); preprocessor_config: VideoMAEImageProcessor, shortest edge 224 bilinear, center crop 224 from margin // 2, ImageNet mean/std",
        },
        Entry {
            id: "vivit-k400",
            subgroup: None,
            method: "ViViT-B/16x2 (google-research/scenic), the Hugging Face port",
            objective: "supervised video classification (ImageNet-21K ViT initialisation)",
            data: "Kinetics-400 (240K videos)",
            arch: Arch::Vivit(VivitConfig::base_k400()),
            preprocess: Some(Preprocess {
                range: InputRange::Signed,
                ..hf_video(256, HALF, HALF)
            }),
            layout: Some(VIDEO_HF_VIVIT),
            weights: Weights::File {
                published: "https://huggingface.co/google/vivit-b-16x2-kinetics400 (pytorch_model.bin)",
            },
            source: "transformers modeling_vivit.py (VivitForVideoClassification: vivit.* backbone without pooler, classifier dropped), 32 frames, 2x16x16 tubelets, joint attention, gelu_fast, LayerNorm eps 1e-6, CLS after the final norm; preprocessor_config: VivitImageProcessor, shortest edge 256 bilinear, center crop 224 from margin // 2, rescale 1/127.5 with offset (-1), then mean = std = 0.5",
        },
    ]
}

/// The entry for `id`, if any.
pub fn entry(id: &str) -> Option<Entry> {
    entries().into_iter().find(|e| e.id == id)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn roles_follow_table_i_and_table_iii() {
        let ids = |role: Role| -> Vec<&'static str> {
            entries()
                .into_iter()
                .filter(|e| e.role() == role)
                .map(|e| e.id)
                .collect()
        };
        assert_eq!(
            ids(Role::Baseline),
            ["pixels", "pixels16", "random-resnet18"]
        );
        assert_eq!(
            ids(Role::Video),
            ["timesformer-k400", "videomae-k400", "vivit-k400"]
        );
        // Table I's 14 and the zoo's three other checkpoints of its methods.
        assert_eq!(ids(Role::TableI).len(), 14 + 3);
        assert_eq!(Role::of("mocov2-resnet50"), Role::TableI);
        assert_eq!(Role::of("not-in-the-zoo"), Role::Baseline);
    }
}
