//! The unmodified openpi-client 0.1.2 (in the simulator venv that `scripts/setup.sh` creates) drives the server:
//! metadata, actions' shape/dtype/values, `ActionChunkBroker`, wog_client's helpers, errors as `RuntimeError`.
//! Also runs python/wog_client's unit tests with the same interpreter. Missing venv = failure, not a skip.

mod common;

use std::path::PathBuf;
use std::process::Command;
use std::sync::Arc;

use wog_serve::testing::DeterministicBackend;
use wog_serve::ServeConfig;

fn repo_root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..").canonicalize().expect("repo root")
}

/// The simulator venv's python (`WOG_SIM_PYTHON` overrides it).
fn sim_python() -> PathBuf {
    let p = std::env::var_os("WOG_SIM_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| repo_root().join(".venvs/sim/bin/python"));
    assert!(
        p.exists(),
        "{} not found: the openpi-client integration test needs the simulator venv; run scripts/setup.sh \
         (it creates .venvs/sim with openpi-client==0.1.2 from requirements-sim.txt)",
        p.display()
    );
    p
}

fn run_python(args: &[&str]) -> String {
    let out = Command::new(sim_python())
        .args(args)
        .env("PYTHONPATH", repo_root().join("python"))
        .current_dir(repo_root())
        .output()
        .expect("running the sim venv's python");
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "python {args:?} failed ({}):\n{text}", out.status);
    text
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn unmodified_openpi_client_drives_the_server() {
    sim_python();
    let backend = Arc::new(DeterministicBackend::new(16, 7));
    let cfg = ServeConfig {
        api_key: Some("k3y".into()),
        expected_image: Some((32, 32)),
        max_batch: 4,
        ..ServeConfig::default()
    };
    let server = common::start(cfg, backend).await;
    let port = server.local_addr().port().to_string();
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/openpi_client_check.py");
    let out = tokio::task::spawn_blocking(move || run_python(&[script.to_str().unwrap(), &port, "k3y"])).await.unwrap();
    assert!(out.contains("ALL OK"), "{out}");
    println!("{out}");
    server.shutdown().await.unwrap();
}

#[test]
fn wog_client_python_unit_tests() {
    let out = run_python(&["-m", "unittest", "discover", "-s", "python/wog_client/tests", "-v"]);
    assert!(out.contains("OK"), "{out}");
}
