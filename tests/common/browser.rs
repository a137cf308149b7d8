//! Headless Chromium over WebDriver (fantoccini) for the browser tests: a chromedriver child on a free
//! loopback port, a session, and a wait for a page condition. Skipped with a message when no browser is
//! installed, unless `CAC_REQUIRE_BROWSER=1` (scripts/test.sh sets it once it installed one).
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use fantoccini::{Client, ClientBuilder};
use serde_json::{json, Value};

/// A chromedriver child process on a free loopback port, killed when dropped.
pub struct Driver {
    child: Child,
    url: String,
    chromium: PathBuf,
}

impl Drop for Driver {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn find(env: &str, names: &[&str]) -> Option<PathBuf> {
    if let Some(p) = std::env::var_os(env) {
        return Some(PathBuf::from(p));
    }
    let path = std::env::var_os("PATH").unwrap_or_default();
    std::env::split_paths(&path)
        .chain([
            PathBuf::from("/usr/bin"),
            PathBuf::from("/usr/lib/chromium"),
        ])
        .flat_map(|d| names.iter().map(move |n| d.join(n)))
        .find(|p| p.is_file())
}

/// The driver, or None (with the reason printed) when no browser is installed and none is required.
pub async fn driver() -> Option<Driver> {
    let required = std::env::var("CAC_REQUIRE_BROWSER").is_ok_and(|v| v == "1");
    let found = (
        find("CAC_CHROMEDRIVER", &["chromedriver"]),
        find("CAC_CHROMIUM", &["chromium", "chromium-browser"]),
    );
    let (Some(driver), Some(chromium)) = found else {
        let why =
            "skipped: no chromium / chromedriver found (apt-get install chromium chromium-driver, \
                   or set CAC_CHROMIUM and CAC_CHROMEDRIVER)";
        assert!(!required, "CAC_REQUIRE_BROWSER=1 but {why}");
        eprintln!("{why}");
        return None;
    };
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let child = Command::new(&driver)
        .arg(format!("--port={port}"))
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap_or_else(|e| panic!("{}: {e}", driver.display()));
    let d = Driver {
        child,
        url: format!("http://127.0.0.1:{port}"),
        chromium,
    };
    let until = Instant::now() + Duration::from_secs(20);
    while reqwest::get(format!("{}/status", d.url)).await.is_err() {
        assert!(Instant::now() < until, "chromedriver did not start");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    Some(d)
}

pub async fn browser(d: &Driver) -> Client {
    let mut caps = serde_json::Map::new();
    caps.insert(
        "goog:chromeOptions".into(),
        json!({
            "binary": d.chromium,
            "args": ["--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                     "--window-size=1500,1000", "--hide-scrollbars"],
        }),
    );
    let connector = hyper_util::client::legacy::connect::HttpConnector::new();
    ClientBuilder::new(connector)
        .capabilities(caps)
        .connect(&d.url)
        .await
        .expect("a chromium session")
}

/// Evaluates `script` (a JavaScript expression) in the page until `ok` holds, for up to 20 s.
pub async fn wait_for(c: &Client, script: &str, ok: impl Fn(&Value) -> bool) -> Value {
    let until = Instant::now() + Duration::from_secs(20);
    loop {
        let v = c
            .execute(&format!("return {script};"), vec![])
            .await
            .unwrap();
        if ok(&v) {
            return v;
        }
        assert!(Instant::now() < until, "{script} stayed {v}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}
