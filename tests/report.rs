//! `pvrkit report` on the committed synthetic results directory
//! (tests/fixtures/report/results, made by scripts/fixtures/make_report_fixture.py).

mod common;

use std::path::{Path, PathBuf};

use common::{pvrkit, python, run_ok, scratch};

fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/report/results")
}

/// The figures the fixture fills, with their pixel sizes (3 PVRs: one row of
/// three PCA panels).
const FIGURES: [(&str, u32, u32); 4] = [
    ("success_gains.png", 1400, 520),
    ("entanglement_vs_success.png", 1000, 450),
    ("progression_vs_success.png", 500, 450),
    ("pca_trajectories.png", 3 * 320 + 120, 380),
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
    for gone in [
        "eval",
        "metrics",
        "cache/r3m-resnet50",
        "cache/vc1-vitb16",
        "runs",
    ] {
        std::fs::remove_dir_all(results.join(gone)).unwrap();
    }
    for gone in ["r3m-resnet50", "vc1-vitb16"] {
        std::fs::remove_file(results.join("probe").join(format!("{gone}.json"))).unwrap();
    }
    let out = dir.join("report");
    report(&results, &out, &[]);
    let markdown = std::fs::read_to_string(out.join("report.md")).unwrap();
    for note in [
        "no eval/episodes.parquet (run `pvrkit evaluate`)",
        "no metrics/ directory",
        "no runs/ directory",
        "dinov2-vitb14: no metrics",
        "short-range entanglement vs average success: no correlation over 0 PVR(s)",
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
    assert_eq!(markdown.matches("| drawer-open/train/1 |").count(), 3);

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
