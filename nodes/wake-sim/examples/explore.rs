use react_wake_sim::probe::Probe;
use react_wake_sim::run::run;
use react_wake_sim::{FlowSetting, WakeParams};
fn main() {
    let p = WakeParams::default();
    for u in [6.0, 15.0, 36.0] {
        let flow = FlowSetting { u_inf_mps: u, ..Default::default() };
        let t0 = std::time::Instant::now();
        let r = run(&p, flow, 1, 1000, 60_000, Probe::Neutral);
        let el = t0.elapsed().as_secs_f64();
        let sm = react_analysis::moving_mean(&r.cop_z, 20);
        let lvl = {
            let mut a: Vec<f64> = sm.iter().map(|v| v.abs()).collect();
            a.sort_by(f64::total_cmp);
            a[a.len() / 2]
        };
        let sw = react_analysis::switches(&sm, 0.5 * lvl).len() as f64 / 600.0;
        println!(
            "U={u} ticks/s={:.0} y2={:.3} a2={:.3} drag={:.4} base={:.3} cop_std={:.4} level={:.4} switch/s={:.3}",
            60000.0 / el,
            r.y2,
            r.a2,
            r.mean_drag(),
            r.mean_base(),
            react_analysis::std_dev(&r.cop_z),
            lvl,
            sw
        );
        let (f, psd) = react_analysis::welch_psd(&r.antisym_cp, 100.0, 2048).unwrap();
        let pk = react_analysis::peak_frequency(&f, &psd, 0.05 * u / 0.216, 0.3 * u / 0.216).unwrap();
        println!("  shedding peak St={:.3}  cp_std_mean={:.4}", pk * 0.216 / u, react_analysis::mean(&r.cp_std));
    }
    for k in [0.5, 1.0, 2.0, 4.0, 8.0] {
        let flow = FlowSetting::default();
        let base = run(&p, flow, 2, 1000, 60_000, Probe::Neutral);
        let c = run(&p, flow, 2, 1000, 60_000, Probe::feedback(k, 0.0, 15.0, 0.216));
        let lp = run(&p, flow, 2, 1000, 60_000, Probe::feedback(k, 0.02, 15.0, 0.216));
        let dd = |r: &react_wake_sim::run::RunRecord| 100.0 * (1.0 - r.mean_drag() / base.mean_drag());
        let dp = |r: &react_wake_sim::run::RunRecord| 100.0 * (1.0 - r.mean_base() / base.mean_base());
        println!("k={k} P: dD={:.2}% dP={:.2}% y2={:.3} a2={:.3} pow={:.4}W | LP: dD={:.2}% dP={:.2}% y2={:.3} a2={:.3} pow={:.4}W", dd(&c), dp(&c), c.y2, c.a2, c.mean_power(), dd(&lp), dp(&lp), lp.y2, lp.a2, lp.mean_power());
    }
}
