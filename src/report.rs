//! Reports of an evaluation: the Markdown summary, CSV, JSON and SVG plots.

use crate::error::{Result, TriageError};
use crate::evaluate::{pearson, Cell, Experiment, HIST_BINS};
use crate::method::Method;
use std::fmt::Write;
use std::path::Path;

pub(crate) fn pct(x: f64) -> String {
    format!("{:.1}", 100.0 * x)
}

pub(crate) fn find<'a>(cells: &'a [Cell], v: &str, m: Method, c: &str, alpha: f32) -> Option<&'a Cell> {
    cells.iter().find(|x| x.key.variant == v && x.key.method == m && x.key.condition == c && (x.key.alpha - alpha).abs() < 1e-6)
}

/// A table row's name: the method's, with the variant's where it is not the paper's form.
fn row_label(variant: &str, m: Method) -> String {
    if variant == "paper" {
        m.label().to_string()
    } else {
        format!("{} ({variant})", m.label())
    }
}

/// A paired comparison of two methods over the same episodes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Paired {
    /// Episodes valid in both.
    pub n: usize,
    /// Success rate of the first minus the second's.
    pub diff: f64,
    /// Newcombe's 95% interval for a difference of paired proportions (his method 10: the
    /// two Wilson intervals combined with the pairs' phi correlation).
    pub ci95: (f64, f64),
    /// McNemar's exact two-sided p-value on the discordant pairs.
    pub p_value: f64,
}

/// The paired comparison of two per-episode strings (`1` success, `0` failure, `x` invalid:
/// dropped with its partner); None where the strings do not pair up (other lengths or none).
pub fn paired(first: &str, second: &str) -> Option<Paired> {
    if first.len() != second.len() || first.is_empty() {
        return None;
    }
    let (mut a, mut b, mut c, mut d) = (0usize, 0usize, 0usize, 0usize);
    for (x, y) in first.bytes().zip(second.bytes()) {
        match (x, y) {
            (b'1', b'1') => a += 1,
            (b'1', b'0') => b += 1,
            (b'0', b'1') => c += 1,
            (b'0', b'0') => d += 1,
            _ => {}
        }
    }
    let n = a + b + c + d;
    if n == 0 {
        return None;
    }
    let nf = n as f64;
    let (p1, p2) = ((a + b) as f64 / nf, (a + c) as f64 / nf);
    let (l1, u1) = crate::sensor::wilson95(a + b, n);
    let (l2, u2) = crate::sensor::wilson95(a + c, n);
    let den = ((a + b) as f64 * (c + d) as f64 * (a + c) as f64 * (b + d) as f64).sqrt();
    let phi = if den > 0.0 { (a as f64 * d as f64 - b as f64 * c as f64) / den } else { 0.0 };
    let diff = p1 - p2;
    let lo = diff - ((p1 - l1).powi(2) - 2.0 * phi * (p1 - l1) * (u2 - p2) + (u2 - p2).powi(2)).max(0.0).sqrt();
    let hi = diff + ((u1 - p1).powi(2) - 2.0 * phi * (u1 - p1) * (p2 - l2) + (p2 - l2).powi(2)).max(0.0).sqrt();
    Some(Paired { n, diff, ci95: (lo.max(-1.0), hi.min(1.0)), p_value: mcnemar_exact(b, c) })
}

/// Two-sided exact McNemar p-value: the binomial(b + c, 1/2) tail at min(b, c), doubled.
pub fn mcnemar_exact(b: usize, c: usize) -> f64 {
    let m = b + c;
    if m == 0 {
        return 1.0;
    }
    let k = b.min(c);
    // log C(m, i) - m log 2, summed from i = 0 to k
    let mut log_c = 0.0f64;
    let mut tail = 0.0f64;
    for i in 0..=k {
        if i > 0 {
            log_c += ((m - i + 1) as f64).ln() - (i as f64).ln();
        }
        tail += (log_c - m as f64 * std::f64::consts::LN_2).exp();
    }
    (2.0 * tail).min(1.0)
}

/// The paired comparison of cell `c` against method `m`'s cell of the same condition and alpha:
/// of the same variant, else the paper's form (Vanilla reads no score: its cells are the same
/// in every variant).
fn paired_with(cells: &[Cell], c: &Cell, m: Method) -> Option<Paired> {
    let other = find(cells, &c.key.variant, m, &c.key.condition, c.key.alpha).or_else(|| find(cells, "paper", m, &c.key.condition, c.key.alpha))?;
    paired(&c.per_episode, &other.per_episode)
}

fn signed_pp(p: &Paired) -> String {
    format!("{:+.1} [{:+.1}, {:+.1}]", 100.0 * p.diff, 100.0 * p.ci95.0, 100.0 * p.ci95.1)
}

/// Pooled Pearson r over the cells matching `pred`.
pub fn pooled_r(cells: &[Cell], pred: impl Fn(&Cell) -> bool) -> f64 {
    let mut m = [0.0; 6];
    for c in cells.iter().filter(|c| pred(c)) {
        for (acc, v) in m.iter_mut().zip(&c.moments) {
            *acc += v;
        }
    }
    pearson(&m)
}

/// A methods x conditions table of one value per cell.
fn method_table(s: &mut String, exp: &Experiment, cells: &[Cell], alpha: f32, title: &str, absent: &str, value: impl Fn(&Cell) -> String) {
    let _ = writeln!(s, "{title}");
    let _ = write!(s, "| method |");
    for c in &exp.conditions {
        let _ = write!(s, " {c} |");
    }
    let _ = writeln!(s, "\n|---|{}", "---:|".repeat(exp.conditions.len()));
    for variant in &exp.variants {
        for &m in exp.methods.iter().filter(|m| m.runs_in(variant)) {
            let _ = write!(s, "| {} |", row_label(variant, m));
            for c in &exp.conditions {
                let v = find(cells, variant, m, c, alpha).map(&value).unwrap_or_else(|| absent.to_string());
                let _ = write!(s, " {v} |");
            }
            let _ = writeln!(s);
        }
    }
}

/// The Markdown summary.
pub fn summary(exp: &Experiment, cells: &[Cell], machine: &str) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "# {}\n", exp.name);
    let _ = writeln!(s, "Made by `triage evaluate` from the experiment file `{}`, report written {}.\n", exp.name, utc_date());
    let _ = writeln!(
        s,
        "{} episodes per cell of {} steps, seed {}, m_a {}, m_e {}, recovery `{}` (n = {}), {} epistemic threshold. Machine: {machine}.\n",
        exp.episodes,
        exp.steps,
        exp.seed,
        exp.m_a,
        exp.m_e,
        exp.recovery,
        exp.recovery_samples,
        if exp.offline_threshold { "offline" } else { "runtime" }
    );
    for &alpha in &exp.alphas {
        let success = |x: &Cell| format!("{} [{}, {}]", pct(x.success_rate), pct(x.ci95.0), pct(x.ci95.1));
        method_table(&mut s, exp, cells, alpha, &format!("## Success rate (%), alpha = {alpha}, with 95% Wilson intervals\n"), "not run", success);
        let rates = |x: &Cell| format!("{} / {} / {} / {}", pct(x.alea_trigger_rate), pct(x.epis_trigger_rate), pct(x.recovery_rate), pct(x.dampening_rate));
        let title = format!("\n## Trigger rates (% of steps), alpha = {alpha}: alea > tau_alea / epis > tau_epis / recovery applied / dampening applied\n");
        method_table(&mut s, exp, cells, alpha, &title, "", rates);
        for base in [Method::Vanilla, Method::TotalU] {
            if !exp.methods.contains(&base) {
                continue;
            }
            let title = format!(
                "\n## Paired difference to {} (percentage points), alpha = {alpha}: the same episodes (initial states, targets, sensor noise), with 95% Newcombe intervals\n",
                base.label()
            );
            let diff = |x: &Cell| paired_with(cells, x, base).map(|p| signed_pp(&p)).unwrap_or_default();
            method_table(&mut s, exp, cells, alpha, &title, "", diff);
        }
        let title = format!(
            "\n## Does the dampening gate feed itself? P(epis > tau_epis at t | the gate switched at t-1) against P(... | it did not), %, alpha = {alpha}\n"
        );
        let feed = |x: &Cell| {
            if x.after_switch_steps == 0 {
                format!("- / {}", pct(x.epis_rate_no_switch))
            } else {
                format!("{} / {}", pct(x.epis_rate_after_switch), pct(x.epis_rate_no_switch))
            }
        };
        method_table(&mut s, exp, cells, alpha, &title, "", feed);
    }
    // episodes the simulator could not carry on: left out of the success rates, and said here
    let invalid: Vec<&Cell> = cells.iter().filter(|c| c.invalid > 0).collect();
    if !invalid.is_empty() {
        let _ = writeln!(
            s,
            "\n## Invalid episodes: the simulation failed there (the environment stopped; left out of the success rates), by reason: a non-finite state or action, or the cube thrown by the solver (moved faster than the scene allows)\n"
        );
        let _ = writeln!(s, "| method | condition | alpha | invalid of episodes | non-finite | cube thrown |\n|---|---|---:|---:|---:|---:|");
        for c in invalid {
            let count = |b: u8| c.per_episode.bytes().filter(|x| *x == b).count();
            let _ = writeln!(
                s,
                "| {} | {} | {} | {} of {} | {} | {} |",
                c.key.method.label(),
                c.key.condition,
                c.key.alpha,
                c.invalid,
                c.episodes,
                count(b'x'),
                count(b'e')
            );
        }
    }
    let _ = writeln!(s, "\n## Pearson r between sigma_alea and sigma_epis (all steps t >= 1), per variant\n");
    let _ = writeln!(s, "| condition |{}\n|---|{}", exp.variants.iter().map(|v| format!(" {v} |")).collect::<String>(), "---:|".repeat(exp.variants.len()));
    for c in &exp.conditions {
        let _ = write!(s, "| {c} |");
        for v in &exp.variants {
            let _ = write!(s, " {:.3} |", pooled_r(cells, |x| &x.key.condition == c && &x.key.variant == v));
        }
        let _ = writeln!(s);
    }
    let _ = write!(s, "| overall |");
    for v in &exp.variants {
        let _ = write!(s, " {:.3} |", pooled_r(cells, |x| &x.key.variant == v));
    }
    let _ = writeln!(s);
    let total: f64 = cells.iter().map(|c| c.wall_s).sum();
    let steps: f64 = cells.iter().map(|c| (c.episodes * exp.steps) as f64).sum();
    let _ = writeln!(s, "\nWall time of the cells: {:.0} s; {:.0} environment steps per second overall.", total, steps / total.max(1e-9));
    if let Some(c) = cells.first() {
        let _ = writeln!(s, "Thresholds: tau_alea = {:.4}, tau_epis = {:.5}.", c.tau_alea, c.tau_epis);
    }
    s.push_str(&crate::suite::summary(exp, cells));
    s
}

/// One row per cell.
pub fn csv(cells: &[Cell]) -> String {
    let mut s = String::from("variant,method,condition,alpha,episodes,successes,invalid,success_rate,ci_low,ci_high,alea_trigger_rate,epis_trigger_rate,recovery_rate,dampening_rate,pearson_r,wall_s,env_steps_per_s,tau_alea,tau_epis,diff_vanilla,diff_vanilla_low,diff_vanilla_high,p_vanilla,diff_total_u,diff_total_u_low,diff_total_u_high,p_total_u,after_switch_steps,epis_rate_after_switch,epis_rate_no_switch\n");
    for c in cells {
        let mut pairs = String::new();
        for base in [Method::Vanilla, Method::TotalU] {
            match paired_with(cells, c, base) {
                Some(p) => {
                    let _ = write!(pairs, ",{:.6},{:.6},{:.6},{:.6}", p.diff, p.ci95.0, p.ci95.1, p.p_value);
                }
                None => pairs.push_str(",,,,"),
            }
        }
        let _ = writeln!(
            s,
            "{},{},{},{},{},{},{},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.2},{:.1},{:.6},{:.6}{},{},{:.6},{:.6}",
            c.key.variant,
            c.key.method.key(),
            c.key.condition,
            c.key.alpha,
            c.episodes,
            c.successes,
            c.invalid,
            c.success_rate,
            c.ci95.0,
            c.ci95.1,
            c.alea_trigger_rate,
            c.epis_trigger_rate,
            c.recovery_rate,
            c.dampening_rate,
            c.pearson_r,
            c.wall_s,
            c.env_steps_per_s,
            c.tau_alea,
            c.tau_epis,
            pairs,
            c.after_switch_steps,
            c.epis_rate_after_switch,
            c.epis_rate_no_switch
        );
    }
    s
}

const COLORS: [&str; 6] = ["#4477aa", "#ee6677", "#228833", "#ccbb44", "#66ccee", "#aa3377"];

fn svg_open(w: f64, h: f64, title: &str) -> String {
    format!("<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\" font-family=\"sans-serif\" font-size=\"12\"><rect width=\"100%\" height=\"100%\" fill=\"white\"/><text x=\"{}\" y=\"18\" text-anchor=\"middle\" font-size=\"14\">{title}</text>\n", w / 2.0)
}

/// Legend entry `k` of a plot: a swatch of series k's colour at `x`, then its label.
fn legend(s: &mut String, x: f64, k: usize, label: &str) {
    let y = 40.0 + 16.0 * k as f64;
    let _ = writeln!(
        s,
        "<rect x=\"{x}\" y=\"{y}\" width=\"10\" height=\"10\" fill=\"{}\"/><text x=\"{}\" y=\"{}\">{label}</text>",
        COLORS[k % 6],
        x + 14.0,
        y + 9.0
    );
}

fn axes(s: &mut String, x0: f64, y0: f64, w: f64, h: f64, ymax: f64, ylabel: &str) {
    let _ = writeln!(
        s,
        "<line x1=\"{x0}\" y1=\"{y0}\" x2=\"{}\" y2=\"{y0}\" stroke=\"black\"/><line x1=\"{x0}\" y1=\"{y0}\" x2=\"{x0}\" y2=\"{}\" stroke=\"black\"/>",
        x0 + w,
        y0 - h
    );
    for i in 0..=4 {
        let v = ymax * i as f64 / 4.0;
        let y = y0 - h * i as f64 / 4.0;
        let _ = writeln!(
            s,
            "<text x=\"{}\" y=\"{}\" text-anchor=\"end\">{v:.2}</text><line x1=\"{x0}\" y1=\"{y}\" x2=\"{}\" y2=\"{y}\" stroke=\"#ddd\"/>",
            x0 - 4.0,
            y + 4.0,
            x0 + w
        );
    }
    let _ = writeln!(s, "<text transform=\"translate(14,{}) rotate(-90)\" text-anchor=\"middle\">{ylabel}</text>", y0 - h / 2.0);
}

/// Trigger rates per condition (alea and epis, of the Decomposed method, or the first method, in
/// the experiment's first variant), with binomial 95% error bars over steps.
pub fn trigger_plot(exp: &Experiment, cells: &[Cell]) -> String {
    let alpha = exp.alphas[0];
    let m = if exp.methods.contains(&Method::Decomposed) { Method::Decomposed } else { exp.methods[0] };
    let (w, h) = (120.0 * exp.conditions.len() as f64 + 120.0, 340.0);
    let mut s = svg_open(w, h, &format!("Trigger rates per condition ({}, alpha {alpha}), 95% intervals", m.label()));
    let (x0, y0, pw, ph) = (70.0, h - 50.0, w - 100.0, h - 100.0);
    axes(&mut s, x0, y0, pw, ph, 1.0, "share of steps");
    let slot = pw / exp.conditions.len() as f64;
    for (i, c) in exp.conditions.iter().enumerate() {
        let Some(x) = find(cells, &exp.variants[0], m, c, alpha) else { continue };
        for (j, (rate, color, name)) in [(x.alea_trigger_rate, COLORS[0], "alea"), (x.epis_trigger_rate, COLORS[1], "epis")].into_iter().enumerate() {
            let n = x.steps_recorded.max(1);
            let (lo, hi) = crate::sensor::wilson95((rate * n as f64).round() as usize, n);
            let bx = x0 + slot * i as f64 + slot * 0.2 + j as f64 * slot * 0.3;
            let bw = slot * 0.28;
            let _ = writeln!(
                s,
                "<rect x=\"{bx:.1}\" y=\"{:.1}\" width=\"{bw:.1}\" height=\"{:.1}\" fill=\"{color}\"><title>{name} {:.3}</title></rect>",
                y0 - ph * rate,
                ph * rate,
                rate
            );
            let cx = bx + bw / 2.0;
            let _ = writeln!(s, "<line x1=\"{cx:.1}\" y1=\"{:.1}\" x2=\"{cx:.1}\" y2=\"{:.1}\" stroke=\"black\"/>", y0 - ph * lo, y0 - ph * hi);
        }
        let _ = writeln!(s, "<text x=\"{:.1}\" y=\"{}\" text-anchor=\"middle\">{c}</text>", x0 + slot * (i as f64 + 0.5), y0 + 16.0);
    }
    let _ = writeln!(
        s,
        "<rect x=\"{}\" y=\"30\" width=\"10\" height=\"10\" fill=\"{}\"/><text x=\"{}\" y=\"39\">alea &gt; tau_alea</text>",
        w - 150.0,
        COLORS[0],
        w - 136.0
    );
    let _ = writeln!(
        s,
        "<rect x=\"{}\" y=\"46\" width=\"10\" height=\"10\" fill=\"{}\"/><text x=\"{}\" y=\"55\">epis &gt; tau_epis</text>",
        w - 150.0,
        COLORS[1],
        w - 136.0
    );
    s.push_str("</svg>\n");
    s
}

/// The first recorded cube-height trajectory of each method under one condition.
pub fn height_plot(exp: &Experiment, cells: &[Cell], condition: &str) -> String {
    let alpha = exp.alphas[0];
    let (w, h) = (640.0, 360.0);
    let mut s = svg_open(w, h, &format!("Cube height, first episode per method, {condition}"));
    let (x0, y0, pw, ph) = (70.0, h - 50.0, w - 220.0, h - 100.0);
    let ymax = 0.5;
    axes(&mut s, x0, y0, pw, ph, ymax, "cube height (m)");
    let _ = writeln!(
        s,
        "<line x1=\"{x0}\" y1=\"{:.1}\" x2=\"{}\" y2=\"{:.1}\" stroke=\"gray\" stroke-dasharray=\"4\"/>",
        y0 - ph * 0.2 / ymax,
        x0 + pw,
        y0 - ph * 0.2 / ymax
    );
    for (k, &m) in exp.methods.iter().enumerate() {
        let Some(x) = find(cells, &exp.variants[0], m, condition, alpha) else { continue };
        let Some(traj) = x.heights.first() else { continue };
        let pts: Vec<String> = traj
            .iter()
            .enumerate()
            .map(|(t, v)| format!("{:.1},{:.1}", x0 + pw * t as f64 / exp.steps as f64, y0 - ph * (*v as f64).clamp(0.0, ymax) / ymax))
            .collect();
        let _ = writeln!(s, "<polyline fill=\"none\" stroke=\"{}\" stroke-width=\"1.5\" points=\"{}\"/>", COLORS[k % 6], pts.join(" "));
        legend(&mut s, w - 140.0, k, m.label());
    }
    let _ = writeln!(s, "<text x=\"{}\" y=\"{}\" text-anchor=\"middle\">control step (success: height above 0.2 m, dashed)</text>", x0 + pw / 2.0, y0 + 30.0);
    s.push_str("</svg>\n");
    s
}

/// The 2-D histogram of (sigma_alea, sigma_epis) over all cells, log-spaced bins, with r.
pub fn hist_plot(cells: &[Cell]) -> String {
    let mut hist = vec![vec![0u64; HIST_BINS]; HIST_BINS];
    for c in cells {
        for (i, row) in c.hist2d.iter().enumerate() {
            for (j, v) in row.iter().enumerate() {
                hist[i][j] += *v as u64;
            }
        }
    }
    let max = hist.iter().flatten().copied().max().unwrap_or(1).max(1) as f64;
    let r = pooled_r(cells, |_| true);
    let (w, h) = (460.0, 460.0);
    let mut s = svg_open(w, h, &format!("sigma_alea vs sigma_epis, all steps (Pearson r = {r:.3})"));
    let (x0, y0, side) = (70.0, h - 60.0, 350.0);
    let cell = side / HIST_BINS as f64;
    for (i, row) in hist.iter().enumerate() {
        for (j, v) in row.iter().enumerate() {
            if *v == 0 {
                continue;
            }
            let t = ((*v as f64).ln_1p() / max.ln_1p()).clamp(0.0, 1.0);
            let shade = (255.0 * (1.0 - t)) as u8;
            let _ = writeln!(
                s,
                "<rect x=\"{:.1}\" y=\"{:.1}\" width=\"{cell:.1}\" height=\"{cell:.1}\" fill=\"rgb({shade},{shade},255)\"><title>{v}</title></rect>",
                x0 + cell * j as f64,
                y0 - cell * (i + 1) as f64
            );
        }
    }
    let _ = writeln!(s, "<rect x=\"{x0}\" y=\"{}\" width=\"{side}\" height=\"{side}\" fill=\"none\" stroke=\"black\"/>", y0 - side);
    for k in 0..=5 {
        let v = 10f64.powi(k - 3);
        let p = side * k as f64 / 5.0;
        let _ = writeln!(
            s,
            "<text x=\"{:.1}\" y=\"{}\" text-anchor=\"middle\">{v}</text><text x=\"{}\" y=\"{:.1}\" text-anchor=\"end\">{v}</text>",
            x0 + p,
            y0 + 16.0,
            x0 - 4.0,
            y0 - p + 4.0
        );
    }
    let _ = writeln!(s, "<text x=\"{}\" y=\"{}\" text-anchor=\"middle\">sigma_alea (log scale)</text>", x0 + side / 2.0, y0 + 34.0);
    let _ = writeln!(s, "<text transform=\"translate(16,{}) rotate(-90)\" text-anchor=\"middle\">sigma_epis (log scale)</text>", y0 - side / 2.0);
    s.push_str("</svg>\n");
    s
}

/// Success versus alpha per method and condition (only when several alphas were run).
pub fn alpha_plot(exp: &Experiment, cells: &[Cell]) -> String {
    let (w, h) = (640.0, 360.0);
    let mut s = svg_open(w, h, "Success rate versus dampening alpha");
    let (x0, y0, pw, ph) = (70.0, h - 50.0, w - 260.0, h - 100.0);
    axes(&mut s, x0, y0, pw, ph, 1.0, "success rate");
    let amax = exp.alphas.iter().cloned().fold(0.0f32, f32::max).max(1e-3) as f64;
    let mut k = 0;
    for v in &exp.variants {
        for &m in &exp.methods {
            for c in &exp.conditions {
                let pts: Vec<String> = exp
                    .alphas
                    .iter()
                    .filter_map(|&a| find(cells, v, m, c, a).map(|x| format!("{:.1},{:.1}", x0 + pw * a as f64 / amax, y0 - ph * x.success_rate)))
                    .collect();
                if pts.is_empty() {
                    continue;
                }
                let _ = writeln!(s, "<polyline fill=\"none\" stroke=\"{}\" stroke-width=\"2\" points=\"{}\"/>", COLORS[k % 6], pts.join(" "));
                legend(&mut s, w - 180.0, k, &format!("{} / {c}", row_label(v, m)));
                k += 1;
            }
        }
    }
    for &a in &exp.alphas {
        let _ = writeln!(s, "<text x=\"{:.1}\" y=\"{}\" text-anchor=\"middle\">{a}</text>", x0 + pw * a as f64 / amax, y0 + 16.0);
    }
    s.push_str("</svg>\n");
    s
}

fn write(path: &Path, text: &str) -> Result<()> {
    crate::evaluate::write_atomic(path, text.as_bytes())
}

/// Writes summary.md, cells.csv, metrics.json and the plots into `dir`.
pub fn write_all(dir: &Path, exp: &Experiment, cells: &[Cell], machine: &str) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| TriageError::Io { path: dir.display().to_string(), reason: e })?;
    write(&dir.join("summary.md"), &summary(exp, cells, machine))?;
    write(&dir.join("cells.csv"), &csv(cells))?;
    let per_condition: serde_json::Map<String, serde_json::Value> =
        exp.conditions.iter().map(|c| (c.clone(), serde_json::json!(pooled_r(cells, |x| &x.key.condition == c)))).collect();
    let metrics = serde_json::json!({
        "experiment": exp,
        "machine": machine,
        "pearson_r": {"per_condition": per_condition, "overall": pooled_r(cells, |_| true)},
        "cells": cells,
    });
    write(&dir.join("metrics.json"), &serde_json::to_string_pretty(&metrics).expect("serialisable"))?;
    write(&dir.join("trigger_rates.svg"), &trigger_plot(exp, cells))?;
    let cond = exp.conditions.iter().find(|c| c.starts_with("compound")).unwrap_or(&exp.conditions[0]);
    write(&dir.join("heights.svg"), &height_plot(exp, cells, cond))?;
    write(&dir.join("alea_epis_hist.svg"), &hist_plot(cells))?;
    if exp.alphas.len() > 1 {
        write(&dir.join("success_vs_alpha.svg"), &alpha_plot(exp, cells))?;
    }
    for (name, svg) in crate::suite::plots(exp, cells) {
        write(&dir.join(name), &svg)?;
    }
    Ok(())
}

/// One curve of [`curve_plot`]: its label and points (x, y, the interval's low and high ends).
pub struct Curve {
    pub label: String,
    pub points: Vec<(f64, f64, f64, f64)>,
}

/// Success rate (0..1) against a severity, one polyline per curve, each point with its
/// interval as an error bar and the intervals as a band; x ticks at every point's x.
pub fn curve_plot(title: &str, xlabel: &str, curves: &[Curve]) -> String {
    let (w, h) = (640.0, 360.0);
    let mut s = svg_open(w, h, title);
    let (x0, y0, pw, ph) = (70.0, h - 50.0, w - 260.0, h - 100.0);
    axes(&mut s, x0, y0, pw, ph, 1.0, "success rate");
    let xs: Vec<f64> = curves.iter().flat_map(|c| c.points.iter().map(|p| p.0)).collect();
    let (xmin, xmax) = xs.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &x| (a.min(x), b.max(x)));
    let span = (xmax - xmin).max(1e-9);
    let px = |x: f64| x0 + pw * (x - xmin) / span;
    for (k, c) in curves.iter().enumerate() {
        let colour = COLORS[k % 6];
        // the 95% band: the intervals' low ends forward, their high ends back
        let band: Vec<String> = c
            .points
            .iter()
            .map(|p| (p.0, p.2))
            .chain(c.points.iter().rev().map(|p| (p.0, p.3)))
            .map(|(x, y)| format!("{:.1},{:.1}", px(x), y0 - ph * y))
            .collect();
        let _ = writeln!(s, "<polygon fill=\"{colour}\" fill-opacity=\"0.15\" stroke=\"none\" points=\"{}\"/>", band.join(" "));
        let pts: Vec<String> = c.points.iter().map(|p| format!("{:.1},{:.1}", px(p.0), y0 - ph * p.1)).collect();
        let _ = writeln!(s, "<polyline fill=\"none\" stroke=\"{colour}\" stroke-width=\"2\" points=\"{}\"/>", pts.join(" "));
        for p in &c.points {
            let _ = writeln!(s, "<line x1=\"{0:.1}\" y1=\"{1:.1}\" x2=\"{0:.1}\" y2=\"{2:.1}\" stroke=\"{colour}\"/>", px(p.0), y0 - ph * p.2, y0 - ph * p.3);
        }
        legend(&mut s, w - 180.0, k, &c.label);
    }
    let mut ticks = xs.clone();
    ticks.sort_by(f64::total_cmp);
    ticks.dedup();
    for x in ticks {
        // the severities are f32 values in the experiment file: print them as written there
        let _ = writeln!(s, "<text x=\"{:.1}\" y=\"{}\" text-anchor=\"middle\">{}</text>", px(x), y0 + 16.0, x as f32);
    }
    let _ = writeln!(s, "<text x=\"{}\" y=\"{}\" text-anchor=\"middle\">{xlabel}</text>", x0 + pw / 2.0, y0 + 36.0);
    s.push_str("</svg>\n");
    s
}

/// Today's date in UTC, `YYYY-MM-DD`, from the system clock (for the reports' headers).
pub fn utc_date() -> String {
    let secs = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0);
    civil_date((secs / 86_400) as i64)
}

/// The proleptic Gregorian date `days` after 1970-01-01 (eras of 400 years, March-based years).
fn civil_date(days: i64) -> String {
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!("{year:04}-{month:02}-{day:02}")
}

/// The last time a progress line went to a stderr that is not a terminal.
static LAST_PROGRESS: std::sync::Mutex<Option<std::time::Instant>> = std::sync::Mutex::new(None);

/// A progress line on stderr: on a terminal rewritten in place (the line cleared first, so that
/// no fragment of a longer earlier line stays); in a captured log, one whole line at most every
/// 10 seconds.
pub fn progress(line: &str) {
    use std::io::IsTerminal;
    if std::io::stderr().is_terminal() {
        eprint!("\r\x1b[2K{line}");
        return;
    }
    let mut last = LAST_PROGRESS.lock().unwrap_or_else(|p| p.into_inner());
    if last.is_none_or(|t| t.elapsed().as_secs_f64() >= 10.0) {
        eprintln!("{line}");
        *last = Some(std::time::Instant::now());
    }
}

/// The final line of a piece of work whose progress [`progress`] showed: on a terminal it
/// replaces the progress line.
pub fn progress_done(line: &str) {
    use std::io::IsTerminal;
    if std::io::stderr().is_terminal() {
        eprintln!("\r\x1b[2K{line}");
    } else {
        eprintln!("{line}");
    }
    *LAST_PROGRESS.lock().unwrap_or_else(|p| p.into_inner()) = None;
}

#[cfg(test)]
mod paired_tests {
    use super::{mcnemar_exact, paired};

    #[test]
    fn mcnemar_against_the_binomial_closed_form() {
        // b = 0, c = 5: 2 x 2^-5; b = c: 1; b = 1, c = 9: 2 x (1 + 10) / 2^10
        assert!((mcnemar_exact(0, 5) - 0.0625).abs() < 1e-12);
        assert_eq!(mcnemar_exact(4, 4), 1.0);
        assert!((mcnemar_exact(1, 9) - 22.0 / 1024.0).abs() < 1e-12);
        assert!((mcnemar_exact(9, 1) - 22.0 / 1024.0).abs() < 1e-12);
    }

    #[test]
    fn newcombe_intervals_cover_the_true_paired_difference() {
        // paired episodes: the same latent draw u decides both methods' success (p1 = 0.80,
        // p2 = 0.74, strongly correlated pairs); over fresh simulated experiments of 400 pairs,
        // the 95% interval must cover p1 - p2 about 95% of the time (1500 experiments:
        // binomial sd 0.6 points)
        use rand::{Rng, SeedableRng};
        let mut rng = rand::rngs::StdRng::seed_from_u64(rand::random());
        let (p1, p2, n, reps) = (0.80f64, 0.74f64, 400usize, 1500usize);
        let mut covered = 0;
        for _ in 0..reps {
            let (mut x, mut y) = (String::new(), String::new());
            for _ in 0..n {
                let u: f64 = rng.gen();
                // a 5% share of the pairs draws independently
                let v: f64 = if rng.gen::<f64>() < 0.05 { rng.gen() } else { u };
                x.push(if u < p1 { '1' } else { '0' });
                y.push(if v < p2 { '1' } else { '0' });
            }
            let p = paired(&x, &y).unwrap();
            // the true difference of this simulation's design: p1 - p2 exactly
            if p.ci95.0 <= p1 - p2 && p1 - p2 <= p.ci95.1 {
                covered += 1;
            }
        }
        let rate = covered as f64 / reps as f64;
        assert!((0.92..=0.985).contains(&rate), "coverage {rate}");
        // invalid episodes drop with their partner; strings that do not pair up give nothing
        let p = paired("1x01", "110x").unwrap();
        assert_eq!((p.n, p.diff), (2, 0.0));
        assert!(paired("1", "10").is_none());
    }
}

#[cfg(test)]
mod date_tests {
    #[test]
    fn civil_dates_against_known_days() {
        // day counts from the epoch, worked out by hand from the calendar
        for (days, want) in [(0, "1970-01-01"), (59, "1970-03-01"), (10_957, "2000-01-01"), (11_016, "2000-02-29"), (20_810, "2026-12-23"), (-1, "1969-12-31")]
        {
            assert_eq!(super::civil_date(days), want, "{days}");
        }
    }
}
