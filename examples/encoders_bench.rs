//! Images/s (clips/s for the video PVRs) of the encoders on closed-form
//! weights, batch × [frames ×] 3 × 224 × 224, CPU. Run by
//! bench/encoders_bench.py and bench/video_bench.py next to PyTorch; alone:
//!
//!     cargo run --release --example encoders_bench -- resnet50 32 3
//!
//! Arguments: model (resnet50 | vitb16 | timesformer | videomae | vivit),
//! batch size (images or clips), timed iterations (after one warm-up).
//! Prints one JSON line.

use std::time::Instant;

use candle_core::{Device, Tensor};
use pvrkit::encoders::{self, closed_form};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let model = args.get(1).map(String::as_str).unwrap_or("resnet50");
    let batch: usize = args.get(2).map(|s| s.parse()).transpose()?.unwrap_or(32);
    let iters: usize = args.get(3).map(|s| s.parse()).transpose()?.unwrap_or(3);
    let id = match model {
        "resnet50" => "vicregl-resnet50",
        "vitb16" => "dino-vitb16",
        "timesformer" => "timesformer-k400",
        "videomae" => "videomae-k400",
        "vivit" => "vivit-k400",
        other => anyhow::bail!(
            "unknown model {other} (resnet50 | vitb16 | timesformer | videomae | vivit)"
        ),
    };
    let entry = encoders::entry(id)?;
    let weights = closed_form::state_dict(&entry.arch.family().expected())?;
    let net = Bench::new(&entry, &weights)?;
    let frames = entry.arch.family().window();
    let x = if frames == 1 {
        Tensor::randn(0f32, 1f32, (batch, 3, 224, 224), &Device::Cpu)?
    } else {
        Tensor::randn(0f32, 1f32, (batch, frames, 3, 224, 224), &Device::Cpu)?
    };
    net.forward(&x)?; // warm-up
    let start = Instant::now();
    for _ in 0..iters {
        net.forward(&x)?;
    }
    let secs = start.elapsed().as_secs_f64();
    println!(
        "{}",
        serde_json::json!({
            "impl": "pvrkit (candle)",
            "model": model,
            "batch": batch,
            "iters": iters,
            "seconds": secs,
            "frames": frames,
            // Images (image PVRs) or clips (video PVRs) per second.
            "images_per_s": (batch * iters) as f64 / secs,
            "rayon_threads": rayon::current_num_threads(),
            // What ran the large matmuls (PVRKIT_SGEMM): OpenBLAS or the gemm crate.
            "matmul": pvrkit::kernels::gemm::Backend::current().describe(),
        })
    );
    Ok(())
}

/// The network alone, built once.
struct Bench(Box<dyn Fn(&Tensor) -> pvrkit::Result<Tensor>>);

impl Bench {
    fn new(
        entry: &encoders::registry::Entry,
        w: &std::collections::BTreeMap<String, Tensor>,
    ) -> anyhow::Result<Self> {
        use encoders::registry::Arch;
        use encoders::{resnet::ResNet, timesformer::Timesformer, videomae::VideoMae};
        use encoders::{vit::VisionTransformer, vivit::Vivit};
        let cpu = encoders::Placement::cpu();
        Ok(match &entry.arch {
            Arch::Resnet(c) => bench(ResNet::new(c, w, &cpu)?, ResNet::forward),
            Arch::Vit(c) => bench(c.build(w, &cpu)?, VisionTransformer::forward),
            Arch::Timesformer(c) => bench(c.build(w, &cpu)?, Timesformer::forward),
            Arch::Videomae(c) => bench(c.build(w, &cpu)?, VideoMae::forward),
            Arch::Vivit(c) => bench(c.build(w, &cpu)?, Vivit::forward),
            _ => anyhow::bail!("not benchmarked"),
        })
    }

    fn forward(&self, x: &Tensor) -> pvrkit::Result<Tensor> {
        (self.0)(x)
    }
}

/// A model and its forward pass as a [`Bench`].
fn bench<M: 'static>(model: M, forward: fn(&M, &Tensor) -> candle_core::Result<Tensor>) -> Bench {
    Bench(Box::new(move |x| {
        forward(&model, x).map_err(|e| pvrkit::Error::InvalidArgument(e.to_string()))
    }))
}
