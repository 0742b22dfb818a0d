//! The monitoring page in a real browser: the simulator, the actuator bridge, a policy
//! server and the monitor as real processes over zenoh on loopback, the page loaded in
//! headless Chromium (Debian's `chromium`, installed by `make test`) and driven over the
//! DevTools protocol: its plots move over two seconds, its node table lists every node,
//! a screenshot is taken, and its e-stop button latches the bridge's e-stop.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod support;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use base64::Engine;
use futures_util::{SinkExt, StreamExt};
use react_messages::RigName;
use react_runtime::{Bus, BusArgs, Mode};
use react_testkit::free_port;
use serde_json::{json, Value};
use support::*;
use tokio_tungstenite::tungstenite::Message;

const NODES: [&str; 4] = ["actuator-bridge", "monitor", "policy-server", "wake-sim"];

/// Debian's Chromium, or `REACT_CHROMIUM`; `make test` installs the package.
fn chromium() -> PathBuf {
    let p = std::env::var_os("REACT_CHROMIUM").map(PathBuf::from).unwrap_or_else(|| PathBuf::from("/usr/bin/chromium"));
    assert!(p.is_file(), "{} missing: `make test` installs Debian's chromium (scripts/browser.sh)", p.display());
    p
}

/// Headless Chromium with the DevTools protocol on a free port; returns it and the
/// browser's WebSocket address.
fn launch_browser(profile: &Path) -> (Proc, String) {
    let mut p = Proc::spawn(Command::new(chromium()).args([
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-quic",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--remote-debugging-port=0",
        "--window-size=1280,1300",
        &format!("--user-data-dir={}", profile.display()),
        "about:blank",
    ]));
    let line = p.wait_for_line("DevTools listening on ", Duration::from_secs(60));
    let ws = line.split("DevTools listening on ").nth(1).unwrap().trim().to_string();
    (p, ws)
}

type Socket = tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

/// A DevTools-protocol session on one page.
struct Page {
    ws: Socket,
    next_id: u64,
    session: Option<String>,
}

impl Page {
    async fn open(browser_ws: &str, url: &str) -> Page {
        let (ws, _) = tokio_tungstenite::connect_async(browser_ws).await.unwrap();
        let mut p = Page { ws, next_id: 0, session: None };
        let target = p.call("Target.createTarget", json!({ "url": url })).await;
        let attached =
            p.call("Target.attachToTarget", json!({ "targetId": target["targetId"], "flatten": true })).await;
        p.session = Some(attached["sessionId"].as_str().unwrap().to_string());
        p
    }

    /// Sends a command and returns its result (events in between are skipped), within 20 s.
    async fn call(&mut self, method: &str, params: Value) -> Value {
        self.next_id += 1;
        let mut msg = json!({ "id": self.next_id, "method": method, "params": params });
        if let Some(s) = &self.session {
            msg["sessionId"] = json!(s);
        }
        self.ws.send(Message::Text(msg.to_string().into())).await.unwrap();
        let deadline = tokio::time::Instant::now() + Duration::from_secs(20);
        loop {
            let m = tokio::time::timeout_at(deadline, self.ws.next()).await.expect("DevTools answer").unwrap().unwrap();
            let Message::Text(t) = m else { continue };
            let v: Value = serde_json::from_str(&t).unwrap();
            if v["id"] == json!(self.next_id) {
                assert!(v.get("error").is_none(), "{method}: {v}");
                return v["result"].clone();
            }
        }
    }

    /// Evaluates `expr` in the page and returns its value (JSON).
    async fn eval(&mut self, expr: &str) -> Value {
        let r = self
            .call("Runtime.evaluate", json!({ "expression": expr, "returnByValue": true, "awaitPromise": true }))
            .await;
        assert!(r.get("exceptionDetails").is_none(), "{expr}: {r}");
        r["result"]["value"].clone()
    }

    /// Waits (bounded) until `expr` is true in the page.
    async fn wait_for(&mut self, expr: &str, timeout: Duration) {
        let deadline = tokio::time::Instant::now() + timeout;
        while self.eval(expr).await != json!(true) {
            assert!(tokio::time::Instant::now() < deadline, "not true within {timeout:?}: {expr}");
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
    }
}

/// What the page has drawn so far.
const SNAPSHOT: &str = "(() => { const m = window.reactMonitor; return { frames: m.frames, lastSeq: m.lastSeq, \
     copz: m.series.copz.y.slice(-100), cmd: m.series.cmdL.y.slice(-100), drag: m.series.drag.y.slice(-100) }; })()";

/// Pixels of the CoP_z plot that are not background: the line is drawn.
const INKED: &str = "(() => { const c = document.getElementById('plot-copz'); \
     const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data; let n = 0; \
     for (let i = 3; i < d.length; i += 4) if (d[i] > 0) n++; return n; })()";

fn numbers(v: &Value) -> Vec<f64> {
    v.as_array().unwrap().iter().map(|x| x.as_f64().unwrap_or(f64::NAN)).collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_page_plots_the_live_wake_lists_the_nodes_and_its_button_latches_the_estop() {
    let ep = free_endpoint();
    let bus = router(&ep).await;
    let dir = tempfile::tempdir().unwrap();
    let rig = RigName::new("sim0").unwrap();
    let _server = node(
        "react-policy-server",
        "policy-server",
        dir.path(),
        &ep,
        "rig = \"sim0\"\ncontroller = \"proportional\"\n",
    );
    let _bridge =
        node("react-actuator-bridge", "actuator-bridge", dir.path(), &ep, "rig = \"sim0\"\noperators = [\"ada\"]\n");
    let _sim = node("react-wake-sim", "wake-sim", dir.path(), &ep, "rig = \"sim0\"\nclock = \"realtime\"\n");
    let port = free_port();
    let _monitor = node("react-monitor", "monitor", dir.path(), &ep, &format!("port = {port}\nrig = \"sim0\"\n"));
    for n in NODES {
        bus.wait_for_node(n, Duration::from_secs(60)).await.unwrap();
    }

    let profile = tempfile::tempdir().unwrap();
    let (_browser, browser_ws) = launch_browser(profile.path());
    let mut page = Page::open(&browser_ws, &format!("http://127.0.0.1:{port}/")).await;
    page.call("Runtime.enable", json!({})).await;
    page.wait_for("!!window.reactMonitor && window.reactMonitor.frames > 100", Duration::from_secs(60)).await;

    // The plots move: two seconds of 100 Hz frames arrive and CoP_z changes.
    let a = page.eval(SNAPSHOT).await;
    tokio::time::sleep(Duration::from_secs(2)).await;
    let b = page.eval(SNAPSHOT).await;
    let ticks = b["lastSeq"].as_u64().unwrap() - a["lastSeq"].as_u64().unwrap();
    let frames = b["frames"].as_u64().unwrap() - a["frames"].as_u64().unwrap();
    assert!((150..=250).contains(&ticks), "{ticks} ticks in 2 s");
    assert_eq!(frames, ticks, "every frame of the two seconds reached the page");
    let (copz_a, copz_b) = (numbers(&a["copz"]), numbers(&b["copz"]));
    assert_eq!(copz_b.len(), 100);
    assert!(copz_b.iter().all(|c| c.is_finite()) && copz_a != copz_b, "CoP_z moves: {copz_b:?}");
    let cmd = numbers(&b["cmd"]);
    assert!(cmd.iter().any(|c| c.abs() > 1e-3), "the proportional controller's commands are plotted: {cmd:?}");
    assert!(numbers(&b["drag"]).iter().all(|d| d.is_finite() && *d > 0.0));
    let inked = page.eval(INKED).await.as_u64().unwrap();
    assert!(inked > 500, "the CoP_z plot has {inked} drawn pixels");

    // The node table lists every node of the graph, alive.
    let rows_expr =
        "[...document.querySelectorAll('#nodes tbody tr')].map(r => [r.dataset.node, r.children[1].textContent])";
    page.wait_for(
        &format!("{rows_expr}.filter(r => r[1] === 'yes').length >= {}", NODES.len()),
        Duration::from_secs(10),
    )
    .await;
    let rows = page.eval(rows_expr).await;
    for n in NODES {
        assert!(
            rows.as_array().unwrap().iter().any(|r| r[0] == json!(n) && r[1] == json!("yes")),
            "{n} missing: {rows}"
        );
    }

    // A screenshot of the live page (REACT_MONITOR_SCREENSHOT keeps it, for the README).
    let shot = page.call("Page.captureScreenshot", json!({ "format": "png" })).await;
    let png = base64::engine::general_purpose::STANDARD.decode(shot["data"].as_str().unwrap()).unwrap();
    assert!(png.starts_with(b"\x89PNG\r\n\x1a\n") && png.len() > 20_000, "{} bytes", png.len());
    let keep = std::env::var_os("REACT_MONITOR_SCREENSHOT").map(PathBuf::from);
    std::fs::write(keep.unwrap_or_else(|| dir.path().join("monitor.png")), &png).unwrap();

    // The button latches the bridge's e-stop, with the operator's name as its source.
    page.eval(
        "document.getElementById('operator').value = 'grace'; document.getElementById('estop-button').click(); true",
    )
    .await;
    let tool = Bus::open(&BusArgs::connect_to(ep.clone(), Mode::Client)).await.unwrap();
    let deadline = tokio::time::Instant::now() + Duration::from_secs(10);
    let latch = loop {
        if let Some(l) = react_runtime::estop::status(&tool, &rig).await.unwrap().latch {
            break l;
        }
        assert!(tokio::time::Instant::now() < deadline, "the bridge never latched the page's e-stop");
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    assert_eq!(latch.source, "monitor page (grace)");
    page.wait_for("document.getElementById('estop-state').textContent.startsWith('LATCHED')", Duration::from_secs(10))
        .await;
}
