//! The summary of an evaluation: means, medians, rank correlations and the splits by head
//! yaw and expression strength.

use smirk::eval::{spearman, spearman_interval};
use smirk::pipeline::Smirk;

use super::{EvaluateArgs, Row};

/// Head-yaw bins (|yaw| in degrees, MediaPipe's or estimated): lower edges; the last is open.
const YAW_BINS: [f32; 4] = [0.0, 15.0, 30.0, 45.0];
/// `jawOpen` bins: closed, open, wide open.
const JAW_BINS: [f32; 3] = [0.0, 0.2, 0.5];
/// Eyes closing: either `eyeBlink` score at least this.
const BLINK: f32 = 0.5;

/// One photo's numbers for the splits.
struct Split {
    nme: f64,
    nme_held_out: f64,
    /// |reference yaw| and |predicted − reference| yaw, degrees.
    yaw: f64,
    yaw_error: f64,
    jaw_open: Option<f64>,
    blink: Option<f64>,
}

/// What the photos add up to: NMEs, re-render L1s, the measure columns paired with the
/// blendshape scores of the photos that have them, and each photo's numbers for the splits.
#[derive(Default)]
pub(super) struct Totals {
    pub(super) nmes: Vec<f64>,
    pub(super) l1s: Vec<f64>,
    pub(super) ours: Vec<[f64; 11]>,
    pub(super) theirs: Vec<[f64; 3]>,
    splits: Vec<Split>,
    /// Fit error before / after (crop pixels), its time (ms).
    fits: Vec<[f32; 3]>,
    /// (confidence, NME) of the photos with a cycle confidence.
    confidence: Vec<(f64, f64)>,
}

impl Totals {
    pub(super) fn add_split(&mut self, r: &Row, scores: Option<&[f32; 3]>) {
        self.splits.push(Split {
            nme: r.nme as f64,
            nme_held_out: r.nme_held_out as f64,
            yaw: r.reference_pose[0].abs() as f64,
            yaw_error: (r.pose[0] - r.reference_pose[0]).abs() as f64,
            jaw_open: scores.map(|s| s[0] as f64),
            blink: scores.map(|s| s[1].max(s[2]) as f64),
        });
        if let Some(f) = r.fit {
            self.fits.push(f);
        }
        if let Some(c) = r.confidence {
            self.confidence.push((c as f64, r.nme as f64));
        }
    }
}

fn mean(v: &[f64]) -> Option<f64> {
    let v: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
    (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
}

fn median(v: &[f64]) -> Option<f64> {
    let mut v: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
    v.sort_by(f64::total_cmp);
    (!v.is_empty()).then(|| v[v.len() / 2])
}

/// The numbers of the photos `keep` picks, under `label`.
fn group(t: &Totals, label: String, keep: impl Fn(&Split) -> bool) -> serde_json::Value {
    let s: Vec<&Split> = t.splits.iter().filter(|s| keep(s)).collect();
    let col = |f: fn(&Split) -> f64| s.iter().map(|x| f(x)).collect::<Vec<_>>();
    serde_json::json!({
        "bin": label,
        "photos": s.len(),
        "nme_mean": mean(&col(|x| x.nme)),
        "nme_median": median(&col(|x| x.nme)),
        "nme_held_out_mean": mean(&col(|x| x.nme_held_out)),
        "yaw_error_median": median(&col(|x| x.yaw_error)),
    })
}

/// Edges to `[lo, hi)` bins with labels like "15-30" and "45+".
fn bins(edges: &[f32]) -> Vec<(f64, f64, String)> {
    (0..edges.len())
        .map(|i| {
            let lo = edges[i] as f64;
            match edges.get(i + 1) {
                Some(&hi) => (lo, hi as f64, format!("{lo}-{hi}")),
                None => (lo, f64::INFINITY, format!("{lo}+")),
            }
        })
        .collect()
}

/// The splits: by head yaw, by `jawOpen` and by blink (the last two on photos with scores).
fn splits(t: &Totals) -> serde_json::Value {
    let by_yaw: Vec<_> = bins(&YAW_BINS)
        .into_iter()
        .map(|(lo, hi, l)| group(t, l, move |s| s.yaw >= lo && s.yaw < hi))
        .collect();
    let by_jaw: Vec<_> = bins(&JAW_BINS)
        .into_iter()
        .map(|(lo, hi, l)| group(t, l, move |s| s.jaw_open.is_some_and(|j| j >= lo && j < hi)))
        .collect();
    let by_blink = vec![
        group(t, format!("<{BLINK}"), |s| {
            s.blink.is_some_and(|b| b < BLINK as f64)
        }),
        group(t, format!(">={BLINK}"), |s| {
            s.blink.is_some_and(|b| b >= BLINK as f64)
        }),
    ];
    let fit = (!t.fits.is_empty()).then(|| {
        let c = |k: usize| t.fits.iter().map(|f| f[k] as f64).collect::<Vec<_>>();
        serde_json::json!({
            "photos": t.fits.len(),
            "error_before_px_mean": mean(&c(0)),
            "error_after_px_mean": mean(&c(1)),
            "ms_mean": mean(&c(2)),
            "ms_median": median(&c(2)),
        })
    });
    serde_json::json!({
        "nme_held_out_mean": mean(&t.splits.iter().map(|s| s.nme_held_out).collect::<Vec<_>>()),
        "yaw_error_median": median(&t.splits.iter().map(|s| s.yaw_error).collect::<Vec<_>>()),
        "yaw_error_mean": mean(&t.splits.iter().map(|s| s.yaw_error).collect::<Vec<_>>()),
        "by_yaw": by_yaw,
        "by_jaw_open": by_jaw,
        "by_blink": by_blink,
        "fit": fit,
    })
}

/// The JSON summary: means, the NME's median, and Spearman correlations (with 95% bootstrap
/// intervals for the headline ones) of the measures against the blendshape scores.
pub(super) fn summary(
    args: &EvaluateArgs,
    smirk: &Smirk,
    photos: usize,
    landmarks: usize,
    t: &Totals,
    pose_source: Option<&str>,
) -> serde_json::Value {
    let pairs = |a: usize, b: usize| -> (Vec<f64>, Vec<f64>) {
        t.ours
            .iter()
            .zip(&t.theirs)
            .map(|(o, t)| (o[a], t[b]))
            .filter(|(o, t)| o.is_finite() && t.is_finite())
            .unzip()
    };
    let rho = |a: usize, b: usize| {
        let (x, y) = pairs(a, b);
        spearman(&x, &y)
    };
    // 95% bootstrap intervals of the headline correlations (1,000 draws, fixed seed).
    let ci = |a: usize, b: usize| {
        let (x, y) = pairs(a, b);
        spearman_interval(&x, &y, 1000, 0)
    };
    let mut sorted = t.nmes.clone();
    sorted.sort_by(f64::total_cmp);
    let (conf, conf_nme): (Vec<f64>, Vec<f64>) = t.confidence.iter().copied().unzip();
    let mut report = serde_json::json!({
        "data": args.data.display().to_string(),
        "fit_steps": smirk.fit_options().steps,
        "head_pose_source": pose_source.unwrap_or("estimated: a 20-step fit to the landmarks"),
        "photos": photos,
        "landmarks": landmarks,
        "mirror_average": smirk.mirror_average(),
        "views": smirk.views().len(),
        "nme_mean": mean(&t.nmes),
        "nme_median": sorted[sorted.len() / 2],
        "mouth_vs_jawOpen_spearman": rho(0, 0),
        "jaw_opening_vs_jawOpen_spearman": rho(8, 0),
        "jaw_param_vs_jawOpen_spearman": rho(10, 0),
        "eyelid_left_vs_eyeBlinkLeft_spearman": rho(1, 1),
        "eyelid_right_vs_eyeBlinkRight_spearman": rho(2, 2),
        "eyelid_left_vs_eyeBlinkRight_spearman": rho(1, 2),
        "eyelid_right_vs_eyeBlinkLeft_spearman": rho(2, 1),
        "eye_closure_right_vs_eyeBlinkRight_spearman": rho(3, 2),
        "eye_closure_left_vs_eyeBlinkLeft_spearman": rho(4, 1),
        "eye_closure_right_vs_eyeBlinkLeft_spearman": rho(3, 1),
        "eye_closure_left_vs_eyeBlinkRight_spearman": rho(4, 2),
        "mouth_vs_jawOpen_spearman_ci95": ci(0, 0),
        "jaw_opening_vs_jawOpen_spearman_ci95": ci(8, 0),
        "jaw_param_vs_jawOpen_spearman_ci95": ci(10, 0),
        "eyelid_left_vs_eyeBlinkLeft_spearman_ci95": ci(1, 1),
        "eyelid_right_vs_eyeBlinkRight_spearman_ci95": ci(2, 2),
        "eye_closure_left_vs_eyeBlinkLeft_spearman_ci95": ci(4, 1),
        "eye_closure_right_vs_eyeBlinkRight_spearman_ci95": ci(3, 2),
        "detected_landmarks": {
            "mouth_vs_jawOpen_spearman": rho(5, 0),
            "jaw_opening_vs_jawOpen_spearman": rho(9, 0),
            "eye_closure_right_vs_eyeBlinkRight_spearman": rho(6, 2),
            "eye_closure_left_vs_eyeBlinkLeft_spearman": rho(7, 1),
        },
        "blendshape_photos": t.ours.len(),
        "rerender_l1_face": mean(&t.l1s),
        "confidence_mean": mean(&conf),
        // Higher confidence should go with lower error: this is negative when it does.
        "confidence_vs_nme_spearman": spearman(&conf, &conf_nme),
        "confidence_vs_nme_spearman_ci95": spearman_interval(&conf, &conf_nme, 1000, 0),
    });
    if let (Some(r), serde_json::Value::Object(extra)) = (report.as_object_mut(), splits(t)) {
        r.extend(extra);
    }
    report
}

/// The summary for a person, on stderr.
pub(super) fn print_summary(
    report: &serde_json::Value,
    photos: usize,
    args: &EvaluateArgs,
    scored: usize,
) {
    let show = |v: &serde_json::Value| match v.as_f64() {
        Some(x) => format!("{x:.3}"),
        None => "n/a".into(),
    };
    // a correlation with its interval: "0.633 [0.50, 0.74]"
    let show_ci = |k: &str| match report[format!("{k}_ci95")].as_array() {
        Some(iv) if iv.len() == 2 => format!(
            "{} [{:.2}, {:.2}]",
            show(&report[k]),
            iv[0].as_f64().unwrap_or(f64::NAN),
            iv[1].as_f64().unwrap_or(f64::NAN)
        ),
        _ => show(&report[k]),
    };
    let detected = &report["detected_landmarks"];
    eprintln!(
        "\n{} photos of {}:\n  NME (landmarks / inter-ocular): mean {} median {}\n  mouth opening (lip gap) vs jawOpen (Spearman [95% bootstrap interval]): {}\n  jaw opening (nose base to lower lip) vs jawOpen: {}\n  jaw parameter (opening) vs jawOpen: {}\n  eyelids vs eyeBlinkLeft/Right (Spearman): {} / {} ({} photos with scores)\n  mesh eye closure (left / right eye) vs eyeBlinkLeft/Right (Spearman): {} / {}\n  the same on the detected landmarks (the ceiling of landmark geometry): mouth {}, jaw {}, eyes {} / {}\n  unedited re-render L1 inside the face: {}",
        photos,
        args.data.display(),
        show(&report["nme_mean"]),
        show(&report["nme_median"]),
        show_ci("mouth_vs_jawOpen_spearman"),
        show_ci("jaw_opening_vs_jawOpen_spearman"),
        show_ci("jaw_param_vs_jawOpen_spearman"),
        show_ci("eyelid_left_vs_eyeBlinkLeft_spearman"),
        show_ci("eyelid_right_vs_eyeBlinkRight_spearman"),
        scored,
        show_ci("eye_closure_left_vs_eyeBlinkLeft_spearman"),
        show_ci("eye_closure_right_vs_eyeBlinkRight_spearman"),
        show(&detected["mouth_vs_jawOpen_spearman"]),
        show(&detected["jaw_opening_vs_jawOpen_spearman"]),
        show(&detected["eye_closure_left_vs_eyeBlinkLeft_spearman"]),
        show(&detected["eye_closure_right_vs_eyeBlinkRight_spearman"]),
        show(&report["rerender_l1_face"]),
    );
    eprintln!(
        "  NME on the held-out points (never fitted): {}; head yaw error (median / mean, degrees, against {}): {} / {}",
        show(&report["nme_held_out_mean"]),
        report["head_pose_source"].as_str().unwrap_or("?"),
        show(&report["yaw_error_median"]),
        show(&report["yaw_error_mean"]),
    );
    if let Some(f) = report["fit"].as_object() {
        eprintln!(
            "  fit ({} steps): landmark error {} -> {} crop px, {} ms median",
            report["fit_steps"],
            show(&f["error_before_px_mean"]),
            show(&f["error_after_px_mean"]),
            show(&f["ms_median"]),
        );
    }
    for (title, key) in [
        ("|yaw|", "by_yaw"),
        ("jawOpen", "by_jaw_open"),
        ("eyeBlink", "by_blink"),
    ] {
        for b in report[key].as_array().into_iter().flatten() {
            if b["photos"].as_u64().unwrap_or(0) > 0 {
                eprintln!(
                    "    {title} {:>6}: {:>4} photos, NME mean {} median {}, held-out {}, yaw error {}",
                    b["bin"].as_str().unwrap_or(""),
                    b["photos"],
                    show(&b["nme_mean"]),
                    show(&b["nme_median"]),
                    show(&b["nme_held_out_mean"]),
                    show(&b["yaw_error_median"]),
                );
            }
        }
    }
}
