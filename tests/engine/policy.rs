//! The policy presets against openpi's own transform code: the inputs and
//! expected outputs in `tests/fixtures/policy/cases.json` were made by
//! `make_fixtures.py`, which runs openpi's Droid/Libero/AlohaInputs,
//! Normalize, Unnormalize, AbsoluteActions and Outputs on them. CPU only.

use std::collections::BTreeMap;
use std::path::PathBuf;

use d2vla::engine::policy::MODEL_CAMERAS;
use d2vla::engine::{Array, EngineError, NormStats, Policy, PolicyInput, PolicyPreset, Value};
use serde_json::Value as Json;

fn fixture_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/policy")
}

fn fixtures() -> Json {
    let text = std::fs::read_to_string(fixture_dir().join("cases.json")).expect("cases.json");
    serde_json::from_str(&text).expect("cases.json parses")
}

fn unhex(s: &str) -> Vec<u8> {
    (0..s.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(&s[i..i + 2], 16).expect("hex"))
        .collect()
}

fn shape(j: &Json) -> Vec<usize> {
    j.as_array()
        .expect("shape")
        .iter()
        .map(|d| d.as_u64().expect("dim") as usize)
        .collect()
}

fn f64s(j: &Json) -> Vec<f64> {
    j.as_array()
        .expect("numbers")
        .iter()
        .map(|x| x.as_f64().expect("number"))
        .collect()
}

/// The fixture's JSON form of a msgpack-numpy value → what a server decodes.
fn decode(j: &Json) -> Value {
    match j {
        Json::Null => Value::Nil,
        Json::Bool(b) => Value::Bool(*b),
        Json::Number(n) if n.is_i64() => Value::Int(n.as_i64().unwrap()),
        Json::Number(n) => Value::Float(n.as_f64().unwrap()),
        Json::String(s) => Value::Str(s.clone()),
        Json::Array(items) => Value::List(items.iter().map(decode).collect()),
        Json::Object(m) => {
            if let Some(a) = m.get("__ndarray__") {
                Value::Array(Array::new(
                    a["dtype"].as_str().unwrap(),
                    shape(&a["shape"]),
                    unhex(a["hex"].as_str().unwrap()),
                ))
            } else if let Some(b) = m.get("__bytes__") {
                Value::Bytes(unhex(b.as_str().unwrap()))
            } else {
                Value::Map(m.iter().map(|(k, v)| (k.clone(), decode(v))).collect())
            }
        }
    }
}

fn stats(all: &Json, name: &str) -> NormStats {
    match name {
        "droid" | "libero" | "aloha" => {
            NormStats::load(&fixture_dir().join(format!("{name}_norm_stats.json"))).unwrap()
        }
        other => NormStats::parse(
            &serde_json::json!({ "norm_stats": all["norm_stats"][other] }).to_string(),
        )
        .unwrap(),
    }
}

fn preset_stats(p: PolicyPreset) -> NormStats {
    NormStats::load(&fixture_dir().join(format!("{p}_norm_stats.json"))).unwrap()
}

fn close(got: f64, want: f64, tol: f64) -> bool {
    (got - want).abs() <= tol * want.abs().max(1.0)
}

#[test]
fn presets_match_openpis_transforms() {
    let all = fixtures();
    let d = all["action_dim"].as_u64().unwrap() as usize;
    let cases = all["cases"].as_array().unwrap();
    let mut per_preset: BTreeMap<String, usize> = BTreeMap::new();
    for case in cases {
        let name = case["name"].as_str().unwrap();
        let preset: PolicyPreset = case["preset"].as_str().unwrap().parse().unwrap();
        *per_preset.entry(preset.to_string()).or_default() += 1;
        let default_prompt = case["server_default_prompt"].as_str().map(str::to_string);
        let policy = Policy::new(preset, stats(&all, case["stats"].as_str().unwrap()))
            .unwrap()
            .with_default_prompt(default_prompt);
        let obs = decode(&case["obs"]);
        let exp = &case["expect"];
        let input = policy
            .input(&obs, d)
            .unwrap_or_else(|e| panic!("{name}: {e}"));

        // Cameras: openpi's uint8 HWC after _parse_image / convert_image;
        // an absent one is its zeros, ours an empty frame, both mask 0.
        let masks: Vec<bool> = exp["masks"]
            .as_array()
            .unwrap()
            .iter()
            .map(|m| m.as_bool().unwrap())
            .collect();
        assert_eq!(input.camera_available, masks, "{name}: masks");
        assert_eq!(input.frames.len(), MODEL_CAMERAS.len());
        for (c, (frame, want)) in input
            .frames
            .iter()
            .zip(exp["images"].as_array().unwrap())
            .enumerate()
        {
            let want_shape = shape(&want["shape"]);
            let want_bytes = unhex(want["hex"].as_str().unwrap());
            if masks[c] {
                assert_eq!(
                    [frame.height, frame.width, 3],
                    [want_shape[0], want_shape[1], want_shape[2]],
                    "{name}: {} shape",
                    MODEL_CAMERAS[c]
                );
                assert_eq!(frame.data, want_bytes, "{name}: {} bytes", MODEL_CAMERAS[c]);
            } else {
                assert_eq!((frame.height, frame.width), (0, 0), "{name}: absent camera");
                assert!(frame.data.is_empty() && want_bytes.iter().all(|&b| b == 0));
            }
        }

        // State: normalized (what the prompt digitizes) and padded to D.
        let norm = f64s(&exp["state_norm"]);
        assert_eq!(input.state_unpadded_normalized.len(), norm.len(), "{name}");
        for (i, (&g, &w)) in input
            .state_unpadded_normalized
            .iter()
            .zip(&norm)
            .enumerate()
        {
            assert!(
                close(g as f64, w, 1e-6),
                "{name}: normalized state {i}: {g} vs {w}"
            );
        }
        let padded = f64s(&exp["state"]);
        assert_eq!(input.state.len(), d);
        for (i, (&g, &w)) in input.state.iter().zip(&padded).enumerate() {
            assert!(
                close(g as f64, w, 1e-6),
                "{name}: padded state {i}: {g} vs {w}"
            );
        }
        assert_eq!(input.raw_state.len(), preset.state_dims());
        assert_eq!(
            Some(input.prompt.as_str()),
            exp["prompt"].as_str(),
            "{name}: prompt"
        );

        // Actions: openpi's output chain on the same model actions.
        let ma = &exp["model_actions"];
        assert_eq!(ma["dtype"], "<f4");
        let model_actions: Vec<f32> = unhex(ma["hex"].as_str().unwrap())
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
            .collect();
        let h = exp["horizon"].as_u64().unwrap() as usize;
        assert_eq!(h, preset.action_horizon());
        let actions = policy.output(&input, &model_actions, h).unwrap();
        assert_eq!(
            shape(&exp["actions_shape"]),
            vec![h, preset.action_dims()],
            "{name}"
        );
        let want = f64s(&exp["actions"]);
        assert_eq!(actions.len(), want.len(), "{name}");
        for (i, (&g, &w)) in actions.iter().zip(&want).enumerate() {
            assert!(
                close(g as f64, w, 1e-5),
                "{name}: action [{}, {}]: {g} vs openpi {w}",
                i / preset.action_dims(),
                i % preset.action_dims()
            );
        }
    }
    // A fixture that lost its cases must not pass.
    for p in PolicyPreset::ALL {
        assert!(
            per_preset.get(p.name()).copied().unwrap_or(0) >= 7,
            "{per_preset:?}"
        );
    }
}

#[test]
fn preset_facts() {
    use PolicyPreset::*;
    for (p, state, actions, format, e, h) in [
        (Droid, 8, 8, "pi05-state", 8, 15),
        (Libero, 8, 7, "text", 5, 10),
        (Aloha, 14, 14, "pi05-state", 25, 50),
    ] {
        assert_eq!(p.name().parse::<PolicyPreset>().unwrap(), p);
        assert_eq!(
            (
                p.state_dims(),
                p.action_dims(),
                p.prompt_format(),
                p.default_execute(),
                p.action_horizon()
            ),
            (state, actions, format, e, h),
            "{p}"
        );
        assert!(p.default_prompt().is_none());
    }
    assert!(matches!(
        "pi0".parse::<PolicyPreset>(),
        Err(EngineError::Config(_))
    ));
    assert_eq!(
        Aloha
            .relative_actions()
            .unwrap()
            .iter()
            .filter(|&&r| r)
            .count(),
        12
    );
    assert!(Droid.relative_actions().is_none() && Libero.relative_actions().is_none());

    let meta = Policy::new(Aloha, preset_stats(Aloha)).unwrap().metadata();
    let pose = meta.get("reset_pose").expect("ALOHA sends its reset pose");
    assert_eq!(
        pose.numbers("reset_pose").unwrap().1,
        vec![0.0, -1.5, 1.5, 0.0, 0.0, 0.0]
    );
    for p in [Droid, Libero] {
        let meta = Policy::new(p, preset_stats(p)).unwrap().metadata();
        assert!(meta.as_map().unwrap().is_empty(), "{p}");
    }
}

// ---------------------------------------------------------------------------------------------
// bad input
// ---------------------------------------------------------------------------------------------

fn u8_image(h: usize, w: usize) -> Value {
    Value::Array(Array::from_u8(vec![h, w, 3], &vec![7; h * w * 3]))
}

fn chw_image(h: usize, w: usize) -> Value {
    Value::Array(Array::from_u8(vec![3, h, w], &vec![9; h * w * 3]))
}

fn droid_obs() -> BTreeMap<String, Value> {
    [
        ("observation/exterior_image_1_left", u8_image(4, 6)),
        ("observation/wrist_image_left", u8_image(2, 2)),
        (
            "observation/joint_position",
            Value::Array(Array::from_f64(vec![7], &[0.1; 7])),
        ),
        ("observation/gripper_position", Value::Float(0.5)),
        ("prompt", Value::str("pick up the cup")),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v))
    .collect()
}

fn libero_obs() -> BTreeMap<String, Value> {
    [
        ("observation/image", u8_image(4, 6)),
        ("observation/wrist_image", u8_image(3, 5)),
        (
            "observation/state",
            Value::Array(Array::from_f32(vec![8], &[0.1; 8])),
        ),
        ("prompt", Value::str("open the drawer")),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v))
    .collect()
}

fn aloha_obs() -> BTreeMap<String, Value> {
    let images = Value::map([
        ("cam_high", chw_image(4, 6)),
        ("cam_left_wrist", chw_image(4, 6)),
    ]);
    [
        ("images", images),
        ("state", Value::Array(Array::from_f64(vec![14], &[0.5; 14]))),
        ("prompt", Value::str("fold the towel")),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v))
    .collect()
}

fn run(p: PolicyPreset, obs: BTreeMap<String, Value>) -> Result<PolicyInput, EngineError> {
    Policy::new(p, preset_stats(p))
        .unwrap()
        .input(&Value::Map(obs), 32)
}

/// An input error whose message has every one of `words`.
#[track_caller]
fn input_error(r: Result<PolicyInput, EngineError>, words: &[&str]) {
    match r {
        Err(EngineError::Input(m)) => {
            for w in words {
                assert!(m.contains(w), "`{m}` lacks `{w}`");
            }
        }
        Err(e) => panic!("expected an input error with {words:?}, got {e}"),
        Ok(_) => panic!("expected an input error with {words:?}, got Ok"),
    }
}

#[test]
fn good_hand_made_observations_pass() {
    use PolicyPreset::*;
    let i = run(Droid, droid_obs()).unwrap();
    assert_eq!((i.frames[0].height, i.frames[0].width), (4, 6));
    assert_eq!(i.raw_state, [[0.1f32; 7].as_slice(), &[0.5]].concat());
    let i = run(Libero, libero_obs()).unwrap();
    assert_eq!(i.prompt, "open the drawer");
    let i = run(Aloha, aloha_obs()).unwrap();
    assert_eq!(i.camera_available, [true, true, false]);
    assert_eq!(i.frames[1].data, vec![9; 4 * 6 * 3]);
}

#[test]
fn missing_keys_are_named() {
    use PolicyPreset::*;
    for (p, obs) in [
        (Droid, droid_obs()),
        (Libero, libero_obs()),
        (Aloha, aloha_obs()),
    ] {
        for key in p.observation_keys() {
            let mut o = obs.clone();
            o.remove(*key);
            input_error(run(p, o), &[key]);
        }
    }
    // The prompt may be left out when the policy has a default.
    let mut o = droid_obs();
    o.remove("prompt");
    let policy = Policy::new(Droid, preset_stats(Droid))
        .unwrap()
        .with_default_prompt(Some("tidy up".into()));
    assert_eq!(policy.input(&Value::Map(o), 32).unwrap().prompt, "tidy up");
    input_error(
        Policy::new(Droid, preset_stats(Droid))
            .unwrap()
            .input(&Value::Int(3), 32),
        &["map"],
    );
}

#[test]
fn bad_images_are_refused() {
    use PolicyPreset::*;
    let key = "observation/image";
    let bad: Vec<(Value, &[&str])> = vec![
        (
            Value::Array(Array::new("|O", vec![2, 2, 3], vec![0; 96])),
            &["object"],
        ),
        (
            Value::Array(Array::new("<c8", vec![2, 2, 3], vec![0; 96])),
            &["complex"],
        ),
        (
            Value::Array(Array::new("<i4", vec![2, 2, 3], vec![0; 48])),
            &["uint8", "float"],
        ),
        (
            Value::Array(Array::new("|b1", vec![2, 2, 3], vec![0; 12])),
            &["uint8"],
        ),
        (
            Value::Array(Array::from_u8(vec![4, 6], &[0; 24])),
            &["HWC or CHW"],
        ),
        (
            Value::Array(Array::from_u8(vec![4, 6, 4], &[0; 96])),
            &["3 channels"],
        ),
        (
            Value::Array(Array::from_u8(vec![0, 6, 3], &[])),
            &["outside 1..=8192"],
        ),
        (
            Value::Array(Array::from_u8(vec![1, 8193, 3], &[0; 8193 * 3])),
            &["8193"],
        ),
        (
            Value::Array(Array::from_u8(vec![4, 6, 3], &[0; 70])),
            &["bytes of data"],
        ),
        (
            Value::Array(Array::new("<f4", vec![2, 2, 3], vec![0; 47])),
            &["bytes of data"],
        ),
        (Value::str("a jpeg?"), &["image array", "string"]),
    ];
    for (img, words) in bad {
        let mut o = libero_obs();
        o.insert(key.into(), img);
        let mut w = vec![key];
        w.extend_from_slice(words);
        input_error(run(Libero, o), &w);
    }
    // ALOHA's images are CHW only; an unknown camera or no cam_high is refused.
    let mut o = aloha_obs();
    o.insert("images".into(), Value::map([("cam_high", u8_image(4, 6))]));
    input_error(run(Aloha, o), &["images/cam_high", "CHW"]);
    let mut o = aloha_obs();
    o.insert(
        "images".into(),
        Value::map([("cam_high", chw_image(4, 6)), ("cam_top", chw_image(4, 6))]),
    );
    input_error(run(Aloha, o), &["cam_top"]);
    let mut o = aloha_obs();
    o.insert(
        "images".into(),
        Value::map([("cam_left_wrist", chw_image(4, 6))]),
    );
    input_error(run(Aloha, o), &["cam_high"]);
    // cam_low is unused but checked, as openpi converts it.
    let mut o = aloha_obs();
    o.insert(
        "images".into(),
        Value::map([("cam_high", chw_image(4, 6)), ("cam_low", u8_image(0, 6))]),
    );
    input_error(run(Aloha, o), &["images/cam_low"]);
    let mut o = aloha_obs();
    o.insert("images".into(), chw_image(4, 6));
    input_error(run(Aloha, o), &["images", "map"]);
}

#[test]
fn bad_states_and_prompts_are_refused() {
    use PolicyPreset::*;
    let f64s = |v: &[f64]| Value::Array(Array::from_f64(vec![v.len()], v));
    let mut o = droid_obs();
    o.insert("observation/joint_position".into(), f64s(&[0.0; 6]));
    input_error(run(Droid, o), &["observation/joint_position", "7"]);
    let mut o = droid_obs();
    o.insert("observation/gripper_position".into(), f64s(&[0.0; 2]));
    input_error(run(Droid, o), &["observation/gripper_position", "1"]);
    let mut o = libero_obs();
    o.insert("observation/state".into(), f64s(&[0.0; 9]));
    input_error(run(Libero, o), &["observation/state", "8"]);
    let mut o = aloha_obs();
    o.insert("state".into(), f64s(&[0.0; 13]));
    input_error(run(Aloha, o), &["state", "14"]);
    for bad in [f64::NAN, f64::INFINITY] {
        let mut s = [0.1; 8];
        s[3] = bad;
        let mut o = libero_obs();
        o.insert("observation/state".into(), f64s(&s));
        input_error(run(Libero, o), &["observation/state", "not finite"]);
    }
    let mut o = libero_obs();
    o.insert(
        "observation/state".into(),
        Value::Array(Array::from_f64(vec![2, 4], &[0.0; 8])),
    );
    input_error(run(Libero, o), &["observation/state", "vector"]);
    let mut o = libero_obs();
    o.insert(
        "observation/state".into(),
        Value::Array(Array::new("<c16", vec![8], vec![0; 128])),
    );
    input_error(run(Libero, o), &["observation/state", "complex"]);
    let mut o = libero_obs();
    o.insert("observation/state".into(), Value::str("0 0 0"));
    input_error(run(Libero, o), &["observation/state", "numbers"]);
    // A state as a list of numbers is read as numpy would.
    let mut o = libero_obs();
    o.insert(
        "observation/state".into(),
        Value::List((0..8).map(|i| Value::Int(i % 2)).collect()),
    );
    assert!(run(Libero, o).is_ok());

    for (bad, word) in [
        (Value::Int(3), "integer"),
        (Value::Nil, "nil"),
        (Value::Bytes(vec![0xc3, 0x28]), "UTF-8"),
        (Value::Array(Array::from_f32(vec![1], &[1.0])), "string"),
    ] {
        let mut o = libero_obs();
        o.insert("prompt".into(), bad);
        input_error(run(Libero, o), &["prompt", word]);
    }
}

#[test]
fn bad_dims_and_model_outputs_are_errors() {
    use PolicyPreset::*;
    let short = NormStats::parse(
        r#"{"norm_stats": {"state": {"q01": [0, 0], "q99": [1, 1]}, "actions": {"q01": [0], "q99": [1]}}}"#,
    )
    .unwrap();
    assert!(matches!(
        Policy::new(Droid, short),
        Err(EngineError::Config(_))
    ));
    let policy = Policy::new(Droid, preset_stats(Droid)).unwrap();
    assert!(matches!(
        policy.input(&Value::Map(droid_obs()), 7),
        Err(EngineError::Config(_))
    ));
    let input = policy.input(&Value::Map(droid_obs()), 32).unwrap();
    assert!(matches!(
        policy.output(&input, &[0.0; 31], 1),
        Err(EngineError::Input(_))
    ));
    let mut nan = vec![0.0f32; 2 * 32];
    nan[40] = f32::NAN;
    assert!(matches!(
        policy.output(&input, &nan, 2),
        Err(EngineError::Numerics(_))
    ));
    assert_eq!(policy.output(&input, &[0.0; 64], 2).unwrap().len(), 16);
}
