//! `d2vla plan`: what a model takes before it loads (the engine's own
//! figure for a tiny checkpoint is checked in tests/quant.rs, beside the
//! engines it loads).

use std::process::Command;

fn plan(args: &[&str]) -> serde_json::Value {
    let out = Command::new(env!("CARGO_BIN_EXE_d2vla"))
        .arg("plan")
        .args(args)
        .arg("--json")
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

/// pi05 at the four weight formats: int8 within 3.8 GB and int4 within
/// 2.2 GB of weights (scales included, the token table on the host), and
/// every buffer within the software adapter's limits.
#[test]
fn pi05_weights_at_each_format() {
    let mut last = u64::MAX;
    for (w, limit) in [
        ("f32", 13e9),
        ("bf16", 6.5e9),
        ("int8", 3.8e9),
        ("int4", 2.2e9),
    ] {
        let v = plan(&["--preset", "pi05", "--weights", w]);
        let bytes = v["weights_bytes"].as_u64().unwrap();
        eprintln!(
            "pi05 {w}: weights {:.3} GB, total {:.3} GB",
            bytes as f64 / 1e9,
            v["total_bytes"].as_u64().unwrap() as f64 / 1e9
        );
        assert!((bytes as f64) <= limit && bytes < last, "{w}: {bytes}");
        assert_eq!(v["fits"], true, "{w}: {}", v["problems"]);
        last = bytes;
    }
    // Four robots: the weights once, the rest four times.
    let one = plan(&["--preset", "pi05", "--weights", "int4"]);
    let four = plan(&["--preset", "pi05", "--weights", "int4", "--robots", "4"]);
    let per = one["per_robot_bytes"].as_u64().unwrap();
    assert_eq!(
        four["total_bytes"].as_u64().unwrap(),
        one["total_bytes"].as_u64().unwrap() + 3 * per
    );
    // A GPU too small says which part does not fit and by how much.
    let small = plan(&["--preset", "pi05", "--weights", "bf16", "--memory-gb", "4"]);
    assert_eq!(small["fits"], false);
    assert!(
        small["problems"][0].as_str().unwrap().contains("more than"),
        "{}",
        small["problems"]
    );
}

#[test]
fn bad_plan_flags_are_errors() {
    for args in [
        vec!["--preset", "pi05", "--robots", "0"],
        vec!["--preset", "nope"],
        vec!["--weights", "int8"],
    ] {
        let out = Command::new(env!("CARGO_BIN_EXE_d2vla"))
            .arg("plan")
            .args(&args)
            .output()
            .unwrap();
        assert!(!out.status.success(), "{args:?}");
        assert!(
            String::from_utf8_lossy(&out.stderr).starts_with("d2vla: "),
            "{args:?}"
        );
    }
}
