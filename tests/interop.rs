//! A Python zenoh client (eclipse-zenoh) with Python msgpack decodes what the Rust runtime
//! publishes, by field name and with the contract's units: what lets a lab tap the bus
//! from a notebook.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod support;

use std::process::Command;
use std::time::{Duration, Instant};

use react_messages::*;
use react_runtime::{Bus, BusArgs, Mode};
use support::*;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn python_decodes_frames_commands_and_setpoints_by_field_name() {
    let ep = free_endpoint();
    let rig = RigName::new("py0").unwrap();
    // A router like `react up` serves; Python joins it as a client.
    let bus =
        Bus::open(&BusArgs { mode: Some(Mode::Router), listen: vec![ep.clone()], ..Default::default() }).await.unwrap();
    let sensors = bus.publisher::<SensorFrame>(&topics::sensors(&rig)).await.unwrap();
    let cmd = bus.publisher::<FlapCommand>(&topics::cmd(&rig)).await.unwrap();
    let setpoint = bus.publisher::<FlapSetpoint>(&topics::setpoint(&rig)).await.unwrap();

    let mut frame = SensorFrame::zeroed(41, now_ns(), 15.0, 1.225, 1.5e-5);
    for (k, p) in frame.pressure_pa.iter_mut().enumerate() {
        *p = -13.5 - 0.125 * k as f32;
    }
    frame.drag_n = 1.375;
    frame.flap_power_w = [0.0625, 0.125];
    frame.flap_voltage_v = [12.0, 11.5];
    frame.flap_angle_rad = Some([0.25, -0.125]);
    let command = FlapCommand {
        seq: 41,
        t_ns: now_ns(),
        action: [0.5, -0.25],
        controller: "proportional".into(),
        policy_version: 3,
        compute_us: 12.5,
    };
    let sp = FlapSetpoint {
        seq: 41,
        t_ns: now_ns(),
        action: [0.5, -0.25],
        angle_rad: [0.125, -0.0625],
        limited: false,
        reason: SetpointReason::Ok,
    };

    let mut py = Proc::spawn(
        Command::new(python()).arg(repo_root().join("tests/python/interop_sub.py")).arg(&ep).arg(rig.as_str()),
    );
    py.wait_for_line("\"ready\"", Duration::from_secs(30));
    // Publish until Python has all three (its subscription propagates asynchronously).
    let deadline = Instant::now() + Duration::from_secs(25);
    while py.child.try_wait().unwrap().is_none() && Instant::now() < deadline {
        sensors.put(&frame).await.unwrap();
        cmd.put(&command).await.unwrap();
        setpoint.put(&sp).await.unwrap();
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let status = py.wait_exit(Duration::from_secs(10));
    assert!(status.success(), "python reader failed:\n{}", py.output());

    let decoded: Vec<serde_json::Value> = py
        .seen
        .iter()
        .filter_map(|l| serde_json::from_str(l).ok())
        .filter(|v: &serde_json::Value| v.get("type").is_some())
        .collect();
    let get = |t: &str| {
        decoded.iter().find(|v| v["type"] == t).unwrap_or_else(|| panic!("{t} not decoded:\n{}", py.output()))["msg"]
            .clone()
    };

    let f = get("SensorFrame");
    assert_eq!(f["seq"], 41);
    assert_eq!(f["pressure_pa"].as_array().unwrap().len(), 64);
    assert_eq!(f["pressure_pa"][0], -13.5);
    assert_eq!(f["pressure_pa"][63], -13.5 - 0.125 * 63.0);
    assert_eq!(f["drag_n"], 1.375);
    assert_eq!(f["flap_power_w"], serde_json::json!([0.0625, 0.125]));
    assert_eq!(f["flap_angle_rad"], serde_json::json!([0.25, -0.125]));
    assert_eq!(f["u_inf_mps"], 15.0);
    assert!((f["rho_kgm3"].as_f64().unwrap() - 1.225).abs() < 1e-6);
    assert_eq!(f["t_ns"].as_u64(), Some(frame.t_ns));

    let c = get("FlapCommand");
    assert_eq!(c["action"], serde_json::json!([0.5, -0.25]));
    assert_eq!(c["controller"], "proportional");
    assert_eq!(c["policy_version"], 3);
    assert_eq!(c["compute_us"], 12.5);

    let s = get("FlapSetpoint");
    assert_eq!(s["reason"], "ok");
    assert_eq!(s["limited"], false);
    assert_eq!(s["angle_rad"], serde_json::json!([0.125, -0.0625]));
    bus.close(Duration::from_secs(2)).await.unwrap();
}
