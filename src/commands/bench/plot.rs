//! `bench --plot`: a hand-written SVG, on the left slow and fast latency
//! against the ratio, on the right slow and fast bars per mode.

use d2vla::engine::Mode;

use super::measure::{Measured, RATIOS};
use crate::cli::report::median;

const W: f64 = 900.0;
const H: f64 = 400.0;
const SLOW: &str = "#1f77b4";
const FAST: &str = "#ff7f0e";

/// The SVG of the bench's modes and sweep.
pub fn plot(
    adapter: &str,
    preset: &str,
    modes: &[(Mode, Measured)],
    sweep: &[(f64, Measured)],
) -> String {
    let all: Vec<f64> = sweep
        .iter()
        .map(|(_, m)| m)
        .chain(modes.iter().map(|(_, m)| m))
        .flat_map(|m| [ms(&m.slow), ms(&m.fast)])
        .flatten()
        .collect();
    let chart = Chart {
        top: 50.0,
        bottom: H - 60.0,
        ymax: nice_ceiling(all.iter().copied().fold(0.0, f64::max).max(1e-3)),
    };
    let mut s = String::new();
    s.push_str(&format!(
        "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{W}\" height=\"{H}\" viewBox=\"0 0 {W} {H}\" font-family=\"sans-serif\" font-size=\"12\">\n"
    ));
    s.push_str("<rect width=\"100%\" height=\"100%\" fill=\"white\"/>\n");
    s.push_str(&format!(
        "<text x=\"{}\" y=\"22\" text-anchor=\"middle\" font-size=\"15\">d2vla bench, {} on {}</text>\n",
        W / 2.0,
        xml_escape(preset),
        xml_escape(adapter)
    ));
    chart.sweep_panel(&mut s, sweep);
    chart.modes_panel(&mut s, modes);
    s.push_str("</svg>\n");
    s
}

/// A median in milliseconds.
fn ms(v: &[f64]) -> Option<f64> {
    median(v).map(|s| s * 1e3)
}

/// The panels' shared vertical geometry: latency 0 … `ymax` ms from
/// `bottom` up to `top`.
struct Chart {
    top: f64,
    bottom: f64,
    ymax: f64,
}

impl Chart {
    fn y_of(&self, v: f64) -> f64 {
        self.bottom - (v / self.ymax) * (self.bottom - self.top)
    }

    /// A panel's axes from `x0` to `x1`: grid lines, title and labels.
    fn axes(&self, s: &mut String, x0: f64, x1: f64, title: &str, xlabel: &str) {
        let (top, bottom) = (self.top, self.bottom);
        s.push_str(&format!(
            "<line x1=\"{x0}\" y1=\"{bottom}\" x2=\"{x1}\" y2=\"{bottom}\" stroke=\"black\"/>\n"
        ));
        s.push_str(&format!(
            "<line x1=\"{x0}\" y1=\"{top}\" x2=\"{x0}\" y2=\"{bottom}\" stroke=\"black\"/>\n"
        ));
        for k in 0..=4 {
            let v = self.ymax * k as f64 / 4.0;
            let y = self.y_of(v);
            s.push_str(&format!(
                "<line x1=\"{x0}\" y1=\"{y:.1}\" x2=\"{x1}\" y2=\"{y:.1}\" stroke=\"#ddd\"/>\n<text x=\"{:.1}\" y=\"{:.1}\" text-anchor=\"end\">{}</text>\n",
                x0 - 6.0,
                y + 4.0,
                trim(v)
            ));
        }
        s.push_str(&format!(
            "<text x=\"{:.1}\" y=\"{:.1}\" text-anchor=\"middle\" font-size=\"13\">{}</text>\n",
            (x0 + x1) / 2.0,
            top - 12.0,
            xml_escape(title)
        ));
        s.push_str(&format!(
            "<text x=\"{:.1}\" y=\"{:.1}\" text-anchor=\"middle\">{}</text>\n",
            (x0 + x1) / 2.0,
            bottom + 36.0,
            xml_escape(xlabel)
        ));
        s.push_str(&format!(
            "<text x=\"{:.1}\" y=\"{:.1}\" text-anchor=\"middle\" transform=\"rotate(-90 {:.1} {:.1})\">median latency (ms)</text>\n",
            x0 - 45.0,
            (top + bottom) / 2.0,
            x0 - 45.0,
            (top + bottom) / 2.0
        ));
    }

    /// Left: latency against ratio (1.0 on the right, as the sweep reads).
    fn sweep_panel(&self, s: &mut String, sweep: &[(f64, Measured)]) {
        let (lx0, lx1) = (80.0, 440.0);
        self.axes(
            s,
            lx0,
            lx1,
            "latency against retention ratio (d2vla)",
            "retention ratio (every consumer)",
        );
        let x_of = |r: f64| lx0 + 20.0 + (r - 0.3) / 0.7 * (lx1 - lx0 - 40.0);
        for r in RATIOS {
            s.push_str(&format!(
                "<text x=\"{:.1}\" y=\"{:.1}\" text-anchor=\"middle\">{r:.1}</text>\n",
                x_of(r),
                self.bottom + 16.0
            ));
        }
        for (pick, colour, label) in [(0usize, SLOW, "slow"), (1, FAST, "fast")] {
            let pts: Vec<(f64, f64)> = sweep
                .iter()
                .filter_map(|(r, m)| {
                    ms(if pick == 0 { &m.slow } else { &m.fast }).map(|v| (x_of(*r), self.y_of(v)))
                })
                .collect();
            if pts.is_empty() {
                continue;
            }
            let line: Vec<String> = pts.iter().map(|(x, y)| format!("{x:.1},{y:.1}")).collect();
            s.push_str(&format!(
                "<polyline points=\"{}\" fill=\"none\" stroke=\"{colour}\" stroke-width=\"2\"/>\n",
                line.join(" ")
            ));
            for (x, y) in &pts {
                s.push_str(&format!(
                    "<circle cx=\"{x:.1}\" cy=\"{y:.1}\" r=\"3.5\" fill=\"{colour}\"/>\n"
                ));
            }
            let ly = self.top + 8.0 + 16.0 * pick as f64;
            s.push_str(&format!(
                "<rect x=\"{:.1}\" y=\"{:.1}\" width=\"12\" height=\"10\" fill=\"{colour}\"/><text x=\"{:.1}\" y=\"{:.1}\">{label} calls</text>\n",
                lx0 + 12.0,
                ly - 9.0,
                lx0 + 30.0,
                ly
            ));
        }
    }

    /// Right: slow/fast bars per mode.
    fn modes_panel(&self, s: &mut String, modes: &[(Mode, Measured)]) {
        let (rx0, rx1) = (540.0, 870.0);
        let bottom = self.bottom;
        self.axes(s, rx0, rx1, "slow and fast calls per mode", "mode");
        let group = (rx1 - rx0) / modes.len().max(1) as f64;
        for (i, (mode, m)) in modes.iter().enumerate() {
            let gx = rx0 + group * i as f64;
            for (j, (v, colour)) in [(ms(&m.slow), SLOW), (ms(&m.fast), FAST)]
                .into_iter()
                .enumerate()
            {
                let x = gx + group * 0.15 + j as f64 * group * 0.35;
                match v {
                    Some(v) => {
                        let y = self.y_of(v);
                        s.push_str(&format!(
                            "<rect x=\"{x:.1}\" y=\"{y:.1}\" width=\"{:.1}\" height=\"{:.1}\" fill=\"{colour}\"/>\n<text x=\"{:.1}\" y=\"{:.1}\" text-anchor=\"middle\" font-size=\"10\">{}</text>\n",
                            group * 0.33,
                            bottom - y,
                            x + group * 0.165,
                            y - 3.0,
                            trim(v)
                        ));
                    }
                    None => s.push_str(&format!(
                        "<text x=\"{:.1}\" y=\"{:.1}\" text-anchor=\"middle\" font-size=\"10\">no fast calls</text>\n",
                        x + group * 0.165,
                        bottom - 4.0
                    )),
                }
            }
            s.push_str(&format!(
                "<text x=\"{:.1}\" y=\"{:.1}\" text-anchor=\"middle\">{}</text>\n",
                gx + group / 2.0,
                bottom + 16.0,
                mode.name()
            ));
        }
    }
}

fn xml_escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

/// A round axis top above `v`: 1, 2 or 5 times a power of ten.
fn nice_ceiling(v: f64) -> f64 {
    let p = 10f64.powf(v.log10().floor());
    [1.0, 2.0, 5.0, 10.0]
        .iter()
        .map(|m| m * p)
        .find(|&c| c >= v)
        .unwrap_or(10.0 * p)
}

fn trim(v: f64) -> String {
    if v >= 10.0 {
        format!("{v:.0}")
    } else if v >= 1.0 {
        format!("{v:.1}")
    } else {
        format!("{v:.2}")
    }
}
