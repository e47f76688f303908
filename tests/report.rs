//! `pvrkit report` on the committed synthetic results directory
//! (tests/fixtures/report/results, made by scripts/fixtures/make_report_fixture.py).

mod common;

use std::path::{Path, PathBuf};

use common::{pvrkit, python, run_ok, scratch};

fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/report/results")
}

/// The figures the fixture fills, with their pixel sizes (11 caches: three
/// rows of up to four PCA panels).
const FIGURES: [(&str, u32, u32); 4] = [
    ("success_gains.png", 1400, 520),
    ("entanglement_vs_success.png", 2 * 560, 480),
    ("progression_vs_success.png", 2 * 560, 480),
    ("pca_trajectories.png", 4 * 320 + 120, 3 * 320 + 60),
];

fn report(results: &Path, out: &Path, extra: &[&str]) -> std::process::Output {
    let mut command = pvrkit();
    command
        .arg("report")
        .arg(results)
        .arg("--out")
        .arg(out)
        .args(extra);
    run_ok(&mut command)
}

/// The Markdown with what depends on the machine or the release replaced.
fn redacted(markdown: &str, results: &Path) -> String {
    markdown
        .replace(&results.display().to_string(), "[RESULTS]")
        .replace(
            &format!("pvrkit {}", env!("CARGO_PKG_VERSION")),
            "pvrkit [VERSION]",
        )
        .replace(
            &format!("pvrkit version: {}", env!("CARGO_PKG_VERSION")),
            "pvrkit version: [VERSION]",
        )
}

#[test]
fn the_report_of_the_fixture() {
    let out = scratch("report-fixture");
    let results = fixture();
    report(&results, &out, &[]);
    let markdown = std::fs::read_to_string(out.join("report.md")).unwrap();
    insta::assert_snapshot!("report_md", redacted(&markdown, &results));

    // Every PNG decodes in full and has its size.
    for (file, width, height) in FIGURES {
        let path = out.join("figures").join(file);
        let script = "import sys; from PIL import Image\n\
                      im = Image.open(sys.argv[1]); im.load(); print(im.format, *im.size)";
        let output = run_ok(std::process::Command::new(python()).args([
            "-c",
            script,
            &path.display().to_string(),
        ]));
        assert_eq!(
            String::from_utf8_lossy(&output.stdout).trim(),
            format!("PNG {width} {height}"),
            "{file}"
        );
        assert!(markdown.contains(&format!("(figures/{file})")), "{file}");
    }

    // The page holds every figure inline, byte for byte, and nothing external.
    let html = std::fs::read_to_string(out.join("report.html")).unwrap();
    assert_eq!(
        html.matches("src=\"data:image/png;base64,").count(),
        FIGURES.len()
    );
    for (file, _, _) in FIGURES {
        let bytes = std::fs::read(out.join("figures").join(file)).unwrap();
        use base64::Engine;
        let inline = base64::engine::general_purpose::STANDARD.encode(bytes);
        assert!(html.contains(&inline), "{file} is not inline");
    }
    // Self-contained: nothing is fetched (Table I names where checkpoints are published, as text).
    for fetched in ["src=\"http", "href=\"http", "url(http"] {
        assert!(!html.contains(fetched), "the HTML fetches {fetched}");
    }
    assert!(html.contains("The PVRs (Table I)") && html.contains("LVD-142M"));
    assert_eq!(html.matches("src=").count(), FIGURES.len());
    assert!(!html.contains("<link") && !html.contains("<script"));
    assert!(html.contains("<td>TE vs none</td>"));
}

/// The fixture's PVRs of one subgroup, as the zoo assigns them.
const VIT: [&str; 3] = ["dinov2-vitb14", "mae-vitb16", "vc1-vitb16"];

#[test]
fn subgroups_are_fitted_on_their_own_points_and_fig_4_leaves_out_the_other_resnets() {
    use pvrkit::encoders::registry::Subgroup;
    use pvrkit::report::{self, Measure};
    let built = report::build(&fixture(), &report::Options::default()).unwrap();
    let (x, y) = (Measure::LongRange, Measure::AverageSuccess);
    let correlation = built
        .correlations
        .iter()
        .find(|c| (c.x, c.y) == (x, y))
        .unwrap();
    // The 9 Table I PVRs and the pixels baseline; never the video PVR.
    assert_eq!(correlation.all.n, 10);
    let groups: Vec<(Subgroup, usize)> = correlation
        .subgroups
        .iter()
        .map(|(g, fit)| (*g, fit.n))
        .collect();
    assert_eq!(
        groups,
        [
            (Subgroup::Vit, 3),
            (Subgroup::Resnet, 3),
            (Subgroup::TemporalResnet, 3)
        ]
    );
    // The ViT fit from the metrics files and the per-PVR success, by hand.
    let (xs, ys): (Vec<f64>, Vec<f64>) = VIT
        .iter()
        .map(|pvr| {
            let metrics: serde_json::Value = serde_json::from_slice(
                &std::fs::read(fixture().join(format!("metrics/{pvr}.json"))).unwrap(),
            )
            .unwrap();
            let success = built.measures.iter().find(|m| m.pvr == *pvr).unwrap();
            (
                metrics["long_range"].as_f64().unwrap(),
                success.average_success.unwrap().0,
            )
        })
        .unzip();
    let expected = pvrkit::stats::pearson(&xs, &ys).unwrap().statistic;
    let (group, vit) = &correlation.subgroups[0];
    assert_eq!(*group, Subgroup::Vit);
    let found = vit.pearson.as_ref().unwrap().statistic;
    assert!((found - expected).abs() < 1e-12, "{found} vs {expected}");
    assert!((found - correlation.all.pearson.as_ref().unwrap().statistic).abs() > 1e-3);
    // The least-squares line goes through the subgroup's centroid.
    let (intercept, slope) = vit.line.unwrap();
    let centroid = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    assert!((intercept + slope * centroid(&xs) - centroid(&ys)).abs() < 1e-12);
    assert_eq!(
        vit.x_range,
        (
            xs.iter().cloned().fold(f64::INFINITY, f64::min),
            xs.iter().cloned().fold(f64::NEG_INFINITY, f64::max)
        )
    );

    // Fig. 4 draws the all-PVR line and the ViT and temporal-ResNet lines; Fig. 6 all four.
    let figures = built.figures();
    let lines = |file: &str| -> Vec<Vec<Option<String>>> {
        let figure = figures.iter().find(|f| f.file == file).unwrap();
        let value = serde_json::to_value(figure).unwrap();
        value["panels"]
            .as_array()
            .unwrap()
            .iter()
            .map(|panel| {
                panel["lines"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|l| l["group"].as_str().map(String::from))
                    .collect()
            })
            .collect()
    };
    let named = |names: &[Option<&str>]| -> Vec<Option<String>> {
        names.iter().map(|n| n.map(String::from)).collect()
    };
    let fig3 = named(&[None, Some("ViT-based"), Some("temporal ResNets")]);
    assert_eq!(lines("entanglement_vs_success.png"), [fig3.clone(), fig3]);
    let fig4 = named(&[
        None,
        Some("ViT-based"),
        Some("ResNet-based"),
        Some("temporal ResNets"),
    ]);
    assert_eq!(lines("progression_vs_success.png"), [fig4.clone(), fig4]);
}

#[test]
fn fig_6_left_is_the_progression_loss_against_the_entanglement_product() {
    use pvrkit::report::{self, Measure};
    let built = report::build(&fixture(), &report::Options::default()).unwrap();
    let product = built
        .correlations
        .iter()
        .find(|c| c.x == Measure::EntanglementProduct)
        .unwrap();
    assert_eq!(product.y, Measure::ProgressionLoss);
    for (pvr, _, x, y) in &product.points {
        let m = built.measures.iter().find(|m| &m.pvr == pvr).unwrap();
        assert_eq!(*x, m.short_range.unwrap() * m.long_range.unwrap());
        assert_eq!(*y, m.progression_loss.unwrap());
    }
    assert_eq!(product.points.len(), 10);
}

#[test]
fn the_figures_are_the_same_on_a_second_run() {
    let first = scratch("report-again-1");
    let second = scratch("report-again-2");
    report(&fixture(), &first, &[]);
    report(&fixture(), &second, &[]);
    for (file, _, _) in FIGURES {
        let a = std::fs::read(first.join("figures").join(file)).unwrap();
        let b = std::fs::read(second.join("figures").join(file)).unwrap();
        assert!(a == b, "{file} differs between runs");
    }
}

#[test]
fn missing_parts_are_notes_not_failures() {
    // One PVR, no metrics, no evaluation: nothing to correlate or test.
    let dir = scratch("report-missing");
    let results = dir.join("results");
    common::copy_dir(&fixture(), &results);
    for gone in ["eval", "metrics", "runs"] {
        std::fs::remove_dir_all(results.join(gone)).unwrap();
    }
    for entry in std::fs::read_dir(results.join("cache")).unwrap() {
        let pvr = entry.unwrap().file_name().into_string().unwrap();
        if pvr != "dinov2-vitb14" {
            std::fs::remove_dir_all(results.join("cache").join(&pvr)).unwrap();
            std::fs::remove_file(results.join("probe").join(format!("{pvr}.json"))).unwrap();
        }
    }
    let out = dir.join("report");
    report(&results, &out, &[]);
    let markdown = std::fs::read_to_string(out.join("report.md")).unwrap();
    for note in [
        "no eval/episodes.parquet (run `pvrkit evaluate`)",
        "no metrics/ directory",
        "no runs/ directory",
        "dinov2-vitb14: no metrics",
        "short-range entanglement vs average success (IQM, none): no correlation over 0 PVR(s)",
    ] {
        assert!(markdown.contains(note), "no note {note:?} in\n{markdown}");
    }
    // The PCA figure is still drawn, for the one cache left.
    assert!(markdown.contains("(figures/pca_trajectories.png)"));
    assert!(!markdown.contains("success_gains.png"));
    let html = std::fs::read_to_string(out.join("report.html")).unwrap();
    assert_eq!(html.matches("data:image/png;base64,").count(), 1);
}

#[test]
fn the_pca_episode_can_be_chosen() {
    let out = scratch("report-pca-episode");
    report(&fixture(), &out, &["--pca-episode", "drawer-open/train/1"]);
    let markdown = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert_eq!(markdown.matches("| drawer-open/train/1 |").count(), 11);

    let out = scratch("report-pca-missing");
    report(&fixture(), &out, &["--pca-episode", "drawer-open/test/7"]);
    let markdown = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(markdown.contains("PCA: cache/vc1-vitb16 has no episode drawer-open/test/7"));
    assert!(!markdown.contains("pca_trajectories.png"));
}

#[test]
fn bad_input_is_a_clear_error() {
    let out = scratch("report-bad");
    let missing = out.join("no-such-results");
    let output = pvrkit()
        .arg("report")
        .arg(&missing)
        .arg("--out")
        .arg(out.join("r"))
        .output()
        .unwrap();
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains("no such results directory"), "{stderr}");

    let output = pvrkit()
        .arg("report")
        .arg(fixture())
        .args(["--out", &out.join("r").display().to_string()])
        .args(["--pca-episode", "drawer-open"])
        .output()
        .unwrap();
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        stderr.contains("expected <task>/<split>/<seed>"),
        "{stderr}"
    );

    // A directory that is no study's output.
    let output = pvrkit()
        .arg("report")
        .arg(&out)
        .args(["--out", &out.join("r").display().to_string()])
        .output()
        .unwrap();
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        stderr.contains("not a study's results directory"),
        "{stderr}"
    );
}

#[test]
fn a_study_file_reports_its_out_directory() {
    let dir = scratch("report-study");
    let study = dir.join("study.toml");
    // `out` relative to the study file, as the study module resolves it.
    common::copy_dir(&fixture(), &dir.join("results"));
    std::fs::write(
        &study,
        "[study]\nname = \"fixture\"\nout = \"results\"\n\
         [archive]\ntasks = [\"bin-picking\", \"drawer-open\"]\n\
         [[pvr]]\nid = \"pixels\"\n",
    )
    .unwrap();
    let out = dir.join("report");
    report(&study, &out, &[]);
    let markdown = std::fs::read_to_string(out.join("report.md")).unwrap();
    let expected = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/snapshots/report__report_md.snap"),
    )
    .unwrap();
    let body = expected.splitn(3, "---\n").nth(2).unwrap();
    assert_eq!(
        redacted(&markdown, &dir.join("results")).trim(),
        body.trim()
    );
}

#[test]
fn table_iii_shows_each_video_pvr_with_the_inference_time_its_encode_measured() {
    let dir = scratch("report-video");
    let markdown = std::fs::read_to_string(fixture_report_markdown(&dir)).unwrap();
    let row = table_row(&markdown, "## Video PVRs (Table III)", "timesformer-k400");
    // T_p = 290 s / 200 steps (the fixture's timing file); its success over
    // the two tasks with none and TE; the paper's figures beside.
    let built = pvrkit::report::build(&fixture(), &Default::default()).unwrap();
    let video = built
        .video
        .iter()
        .find(|v| v.pvr == "timesformer-k400")
        .unwrap();
    let success = |a| format!("{:.4}", video.success[&a]);
    use pvrkit::augment::Augmentation;
    assert_eq!(
        row[2..10],
        [
            "8",
            "1.450 s",
            "cpu (2 threads, OpenBLAS 0.3.21), bench-host, 4 window(s) a pass",
            &success(Augmentation::None),
            &success(Augmentation::Te),
            "≈ 0.145 s",
            "56.9 %",
            "62.4 %"
        ],
        "{row:?}"
    );
    // Without a video PVR there is no Table III.
    let results = dir.join("results");
    common::copy_dir(&fixture(), &results);
    std::fs::remove_dir_all(results.join("cache/timesformer-k400")).unwrap();
    std::fs::remove_dir_all(results.join("runs/timesformer-k400")).unwrap();
    std::fs::remove_dir_all(results.join("timing")).unwrap();
    for file in [
        "metrics/timesformer-k400.json",
        "metrics/timesformer-k400+te.json",
        "probe/timesformer-k400.json",
    ] {
        std::fs::remove_file(results.join(file)).unwrap();
    }
    let eval =
        pvrkit::evaluate::episodes::read_episodes(&results.join("eval/episodes.parquet")).unwrap();
    let kept: Vec<_> = eval
        .into_iter()
        .filter(|r| r.pvr != "timesformer-k400")
        .collect();
    pvrkit::evaluate::episodes::write_episodes(&kept, &results.join("eval/episodes.parquet"))
        .unwrap();
    let out = dir.join("no-video");
    report(&results, &out, &[]);
    let plain = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(!plain.contains("Table III"));
}

/// The cells of the row named `first` in the first table after `heading`.
fn table_row(markdown: &str, heading: &str, first: &str) -> Vec<String> {
    let table = &markdown[markdown
        .find(heading)
        .unwrap_or_else(|| panic!("no {heading} in\n{markdown}"))..];
    table
        .lines()
        .map(|line| {
            line.split('|')
                .map(|c| c.trim().to_string())
                .collect::<Vec<_>>()
        })
        .find(|cells| cells.get(1).map(String::as_str) == Some(first))
        .unwrap_or_else(|| panic!("no {first} row after {heading} in\n{table}"))
}

#[test]
fn the_main_analyses_are_over_single_frame_pvrs_and_the_headline_over_table_i() {
    use pvrkit::augment::Augmentation;
    let built = pvrkit::report::build(&fixture(), &Default::default()).unwrap();
    // 9 Table I PVRs, the pixels baseline and a video PVR (none and TE only).
    let success = built.success.as_ref().unwrap();
    assert_eq!(success.pvrs.len(), 10);
    assert!(success.pvrs.contains(&"pixels".to_string()));
    assert!(!success.pvrs.contains(&"timesformer-k400".to_string()));
    assert!(built.measures.iter().all(|m| m.pvr != "timesformer-k400"));
    let seed_pairs = |c: &pvrkit::report::Comparison| c.result.n;
    // The paired tests over the single-frame PVRs: 10 PVRs × 2 tasks × 3 seeds.
    assert_eq!(seed_pairs(&built.comparisons[0]), 10 * 2 * 3);
    // The headline over Table I's 9: 54 policies a comparison, 27 a task.
    let headline = built.headline.as_ref().unwrap();
    assert!(headline.table_i);
    assert_eq!(headline.pvrs.len(), 9);
    assert!(!headline.pvrs.contains(&"pixels".to_string()));
    let tests: Vec<(Augmentation, Augmentation, usize)> = headline
        .tests
        .iter()
        .map(|c| (c.a, c.b, c.result.n))
        .collect();
    assert_eq!(
        tests,
        [
            (Augmentation::Te, Augmentation::None, 54),
            (Augmentation::Te, Augmentation::Flare, 54)
        ]
    );
    assert_eq!(headline.per_task.len(), 2);
    assert!(headline.per_task.iter().all(|(_, c)| c.result.n == 27));
    // The average is the mean of the Table I cells' IQM, by hand.
    let cells: Vec<f64> = headline
        .pvrs
        .iter()
        .flat_map(|pvr| {
            success
                .tasks
                .iter()
                .map(|task| success.cell(pvr, task, Augmentation::Te).unwrap().iqm)
        })
        .collect();
    let by_hand = cells.iter().sum::<f64>() / cells.len() as f64;
    assert_eq!(headline.average[&Augmentation::Te], (by_hand, 18));

    let dir = scratch("report-coverage");
    let markdown = std::fs::read_to_string(fixture_report_markdown(&dir)).unwrap();
    let none = table_row(&markdown, "## Against the paper", "none");
    assert_eq!(
        none[2..5],
        [
            format!("{:.2} %", 100.0 * headline.average[&Augmentation::None].0),
            "18".to_string(),
            "56.11 %".to_string()
        ]
    );
    let te_none = table_row(&markdown, "## Against the paper", "TE vs none");
    assert_eq!(
        (te_none[2].as_str(), te_none[6].as_str()),
        ("54", "< 1e-30")
    );
    let te_flare = table_row(&markdown, "## Against the paper", "TE vs FLARE");
    assert_eq!(te_flare[6..8], ["≈ 4.38e-5", "≈ 1.47e-4"]);
    assert!(
        markdown.contains("are over the 9 Table I PVRs (densecl-resnet50, dinov2-vitb14,"),
        "{markdown}"
    );
    assert!(markdown.contains("vip-resnet50) and 1 weight-free baseline (pixels)."));
    assert!(markdown.contains("The video PVRs (timesformer-k400) are Table III's experiment"));
    // §V-B: the paper's PVR+TE pair beside TE alone; features ⊕ TE over the 10, without it.
    let te_alone = table_row(
        &markdown,
        "### Entanglement with the augmentations",
        "TE alone",
    );
    assert_eq!(te_alone[6..9], ["PVR+TE", "0.9334", "0.1520"]);
    let pvr_te = table_row(
        &markdown,
        "### Entanglement with the augmentations",
        "PVR+TE",
    );
    assert_eq!(pvr_te[3], "10");
    assert_eq!(pvr_te[6..9], ["–", "–", "–"]);
    // Table II: the paper's average whatever the tasks, its per-task cells only on its four.
    let paper = table_row(
        &markdown,
        "## Causal transformer (Table II)",
        "the paper (R3M)",
    );
    assert_eq!(paper[3..6], ["–", "–", "68.0 %"]);
    // The paper's figure numbers, in order of appearance.
    for caption in [
        "Fig. 3: IQM success",
        "Fig. 4: short- and long-range",
        "Fig. 6: left",
        "Fig. 1: each PVR",
    ] {
        assert!(markdown.contains(caption), "no caption {caption:?}");
    }
    assert!(!markdown.contains("Fig. 5"));
    // Fig. 1: each title and the table carry the policy's success on the task.
    let panel = built.pca.iter().find(|p| p.pvr == "dinov2-vitb14").unwrap();
    let cell = success
        .cell("dinov2-vitb14", &panel.task, Augmentation::None)
        .unwrap();
    assert_eq!(panel.policy_success, Some((cell.iqm, 3)));
    let row = table_row(
        &markdown,
        "## Feature trajectories (Fig. 1)",
        "dinov2-vitb14",
    );
    assert_eq!(row[2], format!("{:.4} (3)", cell.iqm));
    let figures = built.figures();
    let pca = figures
        .iter()
        .find(|f| f.file == "pca_trajectories.png")
        .unwrap();
    let spec = serde_json::to_value(pca).unwrap();
    let title = spec["panels"][0]["title"].as_str().unwrap().to_string();
    assert!(
        title.contains("policy ") && title.contains("%\nexpert: "),
        "{title}"
    );
}

/// The fixture's own report (no video PVR), written under `dir`.
fn fixture_report_markdown(dir: &Path) -> PathBuf {
    let out = dir.join("plain-report");
    report(&fixture(), &out, &[]);
    out.join("report.md")
}
