//! The figures `demo` and `bench` print: medians, milliseconds, bytes, and
//! the history tokens a call read.

use d2vla::engine::CallKind;

/// The median (the mean of the middle two of an even count).
pub fn median(values: &[f64]) -> Option<f64> {
    let mut v: Vec<f64> = values.to_vec();
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    Some(if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    })
}

pub fn fmt_ms(seconds: Option<f64>) -> String {
    seconds.map_or("-".to_string(), |s| format!("{:.2} ms", s * 1e3))
}

pub fn fmt_bytes(b: u64) -> String {
    if b >= 1 << 30 {
        format!("{:.2} GiB", b as f64 / (1u64 << 30) as f64)
    } else if b >= 1 << 20 {
        format!("{:.2} MiB", b as f64 / (1u64 << 20) as f64)
    } else {
        format!("{:.1} KiB", b as f64 / 1024.0)
    }
}

/// History tokens each consumer read in the last call (view entries minus
/// the current block's, age 0); `None` for a consumer that did not run.
pub fn history_read(kind: CallKind, views: &[Vec<(usize, usize)>; 3]) -> [Option<usize>; 3] {
    let hist = |v: &Vec<(usize, usize)>| v.iter().filter(|&&(age, _)| age != 0).count();
    match kind {
        CallKind::Slow => [Some(hist(&views[0])), Some(hist(&views[1])), None],
        CallKind::Fast => [None, None, Some(hist(&views[2]))],
    }
}
