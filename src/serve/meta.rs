//! The metadata frame sent on connect: openpi's keys (the policy's
//! `policy_metadata`: `{}` for DROID and LIBERO, ALOHA's `reset_pose`) plus
//! a `d2vla` map (with the real-time chunking settings: `rtc`, and under
//! `--rtc` `rtc_schedule`, `rtc_max_guidance`, `control_hz`), so a client can learn what it talks to without reading
//! the server's flags.

use crate::engine::policy::MODEL_CAMERAS;
use crate::engine::{Engine, Robot, Value};
use crate::kernels::Gpu;

use super::ServeConfig;

/// `policy_metadata` ⊕ `{"d2vla": {…}}`.
pub(crate) fn metadata(
    config: &ServeConfig,
    robot: &Robot,
    engine: &Engine,
    gpu: &Gpu,
    seed: u64,
) -> Value {
    let cfg = engine.config();
    let o = engine.options();
    let preset = robot.policy().preset();
    let int = |n: usize| Value::Int(n as i64);
    let weights = format!("{:?}", config.model_options.matmul_dtype).to_lowercase();
    let info = gpu.info();
    let mut d2vla = vec![
        ("version", Value::str(env!("CARGO_PKG_VERSION"))),
        ("mode", Value::str(o.mode.name())),
        ("policy", Value::str(preset.name())),
        ("prompt_format", Value::str(robot.format().to_string())),
        ("action_horizon", int(cfg.action_horizon)),
        ("execute", int(o.e)),
        ("V", int(o.v)),
        ("n_slow", int(o.n_slow)),
        ("n_fast", int(o.n_fast)),
        ("steps", int(o.steps)),
        ("action_dim", int(cfg.action_dim)),
        ("robot_action_dim", int(preset.action_dims())),
        ("state_dim", int(cfg.action_dim)),
        ("robot_state_dim", int(preset.state_dims())),
        (
            "cameras",
            Value::List(
                MODEL_CAMERAS[..cfg.cameras.min(MODEL_CAMERAS.len())]
                    .iter()
                    .map(|c| Value::str(*c))
                    .collect(),
            ),
        ),
        ("image_size", int(cfg.vision.image_size)),
        ("weights", Value::str(weights)),
        ("adapter", Value::Bool(cfg.adapter.is_some() && o.fast_path)),
        ("gpu", Value::str(info.name.as_str())),
        ("backend", Value::str(format!("{:?}", info.backend))),
        ("seed", Value::Int(seed as i64)),
    ];
    d2vla.push(("rtc", Value::Bool(config.rtc.is_some())));
    if let Some(rtc) = &config.rtc {
        d2vla.push(("rtc_schedule", Value::str(rtc.options.schedule.name())));
        d2vla.push(("rtc_max_guidance", Value::Float(rtc.options.max_guidance)));
        if let Some(hz) = rtc.control_hz {
            d2vla.push(("control_hz", Value::Float(hz)));
        }
    }
    if let Some(p) = &config.default_prompt {
        d2vla.push(("default_prompt", Value::str(p.as_str())));
    }
    let mut m = match robot.policy().metadata() {
        Value::Map(m) => m,
        _ => Default::default(),
    };
    m.insert("d2vla".into(), Value::map(d2vla));
    Value::Map(m)
}
