//! End-to-end tests of the `wog` binary: train the tiny preset for 3 steps, serve it to the unmodified
//! openpi-client, predict with `wog act`, and inspect a LeRobot fixture with `wog dataset info`.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::mpsc;
use std::sync::OnceLock;
use std::time::Duration;

const WOG: &str = env!("CARGO_BIN_EXE_wog");

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..").canonicalize().expect("workspace root")
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("wog-cli-test-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("temp dir");
    d
}

fn wog(args: &[&str]) -> Output {
    Command::new(WOG).args(args).current_dir(root()).output().expect("running the wog binary")
}

fn ok(out: Output, what: &str) -> String {
    assert!(
        out.status.success(),
        "{what} failed ({}):\nstdout: {}\nstderr: {}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).expect("utf-8 stdout")
}

/// A 3-step run of the tiny stage-1 preset, trained once per test binary.
fn checkpoint() -> &'static Path {
    static CK: OnceLock<PathBuf> = OnceLock::new();
    CK.get_or_init(|| {
        let out = tmp("run");
        let set_out = format!("run.out_dir={}", out.display());
        let args = [
            "train",
            "--config",
            "configs/train/stage1.toml",
            "--set",
            "run.steps=3",
            "--set",
            &set_out,
            "--set",
            "run.threads=1",
        ];
        ok(wog(&args), "wog train (tiny stage1, 3 steps)");
        out
    })
}

fn write_png(path: &Path, w: u32, h: u32) {
    let img = image::RgbImage::from_fn(w, h, |x, y| image::Rgb([(x * 7) as u8, (y * 5) as u8, ((x + y) * 3) as u8]));
    img.save(path).expect("writing the test PNG");
}

/// Kills the server when the test ends, even on a failed assertion.
struct Server(Child);

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

#[test]
fn serve_drives_unmodified_openpi_client() {
    let python =
        std::env::var_os("WOG_SIM_PYTHON").map(PathBuf::from).unwrap_or_else(|| root().join(".venvs/sim/bin/python"));
    assert!(
        python.exists(),
        "{} is missing: the simulator/client venv (openpi-client 0.1.2) is created by scripts/setup.sh — run it first \
         (or point WOG_SIM_PYTHON at a python with openpi-client)",
        python.display()
    );
    let ck = checkpoint();
    let mut child = Command::new(WOG)
        .args(["serve", "--checkpoint", ck.to_str().unwrap(), "--port", "0"])
        .current_dir(root())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("starting wog serve");
    let stderr = child.stderr.take().unwrap();
    let server = Server(child);
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        // Forward the announce line, then keep draining so the server never blocks on a full pipe.
        for line in BufReader::new(stderr).lines().map_while(Result::ok) {
            if let Some(addr) = line.strip_prefix("serving wog-tiny on ws://") {
                let _ = tx.send(addr.to_string());
            }
        }
    });
    let addr = rx
        .recv_timeout(Duration::from_secs(30))
        .expect("wog serve did not print `serving wog-tiny on ws://…` within 30 s");
    let port = addr.rsplit(':').next().unwrap();
    let script = root().join("crates/wog-cli/tests/openpi_client_drive.py");
    let out =
        Command::new(&python).arg(&script).args([port, "16", "2", "32"]).output().expect("running the openpi client");
    drop(server);
    let stdout = ok(out, "openpi client against wog serve");
    assert!(stdout.contains("openpi-client OK"), "client output: {stdout}");
}

#[test]
fn act_prints_a_chunk_for_a_png() {
    let ck = checkpoint();
    let dir = tmp("act");
    let good = dir.join("good.png");
    let odd = dir.join("odd.png");
    write_png(&good, 32, 32);
    write_png(&odd, 48, 40);
    let ck = ck.to_str().unwrap();
    let out = ok(wog(&["act", "--checkpoint", ck, "--image", good.to_str().unwrap(), "--prompt", "push"]), "wog act");
    let v: serde_json::Value = serde_json::from_str(out.trim()).expect("wog act prints JSON");
    let rows = v["actions"].as_array().expect("actions is a list");
    assert_eq!(rows.len(), 16, "horizon");
    assert!(rows.iter().all(|r| r
        .as_array()
        .is_some_and(|r| r.len() == 2 && r.iter().all(|x| x.as_f64().is_some_and(f64::is_finite)))));
    // The synthetic tiny run has no norm_stats.json, so the chunk stays normalised and says so.
    assert_eq!(v["normalised"], serde_json::Value::Bool(true));

    let bad = wog(&["act", "--checkpoint", ck, "--image", odd.to_str().unwrap(), "--prompt", "push"]);
    assert!(!bad.status.success(), "a 48x40 image must be refused without --resize");
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(err.contains("odd.png") && err.contains("--resize"), "error line: {err}");
    let out = ok(
        wog(&["act", "--checkpoint", ck, "--image", odd.to_str().unwrap(), "--prompt", "push", "--resize"]),
        "wog act --resize",
    );
    let v: serde_json::Value = serde_json::from_str(out.trim()).expect("JSON");
    assert_eq!(v["actions"].as_array().unwrap().len(), 16);

    // bf16 inference (autocast) answers the same shape; an unknown dtype is one line naming the flag.
    let good = good.to_str().unwrap();
    let out =
        ok(wog(&["act", "--checkpoint", ck, "--image", good, "--prompt", "push", "--dtype", "bf16"]), "--dtype bf16");
    let v: serde_json::Value = serde_json::from_str(out.trim()).expect("JSON");
    assert_eq!(v["actions"].as_array().unwrap().len(), 16);
    let bad = wog(&["act", "--checkpoint", ck, "--image", good, "--prompt", "push", "--dtype", "fp8"]);
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(!bad.status.success() && err.contains("--dtype") && err.contains("fp8"), "error line: {err}");
}

#[test]
fn dataset_info_text_and_json() {
    let ds = "fixtures/lerobot/v30_h264";
    let text = ok(wog(&["dataset", "info", ds]), "wog dataset info");
    for needle in
        ["episodes  3", "frames    28", "fps       10", "observation.image", "codec=h264", "pick up the red block"]
    {
        assert!(text.contains(needle), "`{needle}` missing from:\n{text}");
    }
    let json = ok(wog(&["dataset", "info", ds, "--json"]), "wog dataset info --json");
    let v: serde_json::Value = serde_json::from_str(&json).expect("--json prints JSON");
    assert_eq!(v["episodes"], 3);
    assert_eq!(v["codebase_version"], "v3.0");
    let feats = v["features"].as_array().expect("features list");
    assert!(feats.iter().any(|f| f["name"] == "observation.image" && f["codec"] == "h264"), "{json}");

    let missing = wog(&["dataset", "info", "fixtures/lerobot/does-not-exist"]);
    assert!(!missing.status.success());
    let err = String::from_utf8_lossy(&missing.stderr);
    assert!(err.contains("does-not-exist") && err.lines().count() == 1, "one error line naming the path: {err}");
}

fn copy_dir(src: &Path, dst: &Path) {
    std::fs::create_dir_all(dst).unwrap();
    for e in std::fs::read_dir(src).unwrap() {
        let e = e.unwrap();
        let to = dst.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &to);
        } else {
            std::fs::copy(e.path(), &to).unwrap();
        }
    }
}

#[test]
fn cache_build_runs_the_model_encoder_once() {
    let ds = tmp("cache").join("ds");
    copy_dir(&root().join("fixtures/lerobot/v30_h264"), &ds);
    let args =
        ["cache", "build", "--dataset", ds.to_str().unwrap(), "--model", "configs/models/tiny.toml", "--seed", "0"];
    let first = wog(&args);
    let err1 = String::from_utf8_lossy(&first.stderr).to_string();
    let dir = ok(first, "wog cache build");
    let dir = PathBuf::from(dir.trim());
    assert!(dir.starts_with(&ds) && dir.is_dir(), "cache folder {}", dir.display());
    assert!(err1.contains("built"), "first build: {err1}");
    let second = wog(&args);
    let err2 = String::from_utf8_lossy(&second.stderr).to_string();
    assert_eq!(PathBuf::from(ok(second, "wog cache build (again)").trim()), dir);
    assert!(err2.contains("up to date"), "a valid cache must be reused: {err2}");
    // Another seed means other (random-initialised) encoder weights: another cache key.
    let other = ok(wog(&[&args[..6], &["--seed", "1"]].concat()), "wog cache build --seed 1");
    assert_ne!(PathBuf::from(other.trim()), dir);
}

/// A copy of the shared test run's latest checkpoint folder, at `<tmp(name)>/ck`, for a test to edit.
fn latest_checkpoint_copy(name: &str) -> PathBuf {
    let src = checkpoint().join("checkpoints");
    let step = std::fs::read_to_string(src.join("latest")).expect("latest").trim().to_string();
    let ck = tmp(name).join("ck");
    copy_dir(&src.join(&step), &ck);
    ck
}

#[test]
fn act_unnormalises_with_the_checkpoint_norm_stats() {
    let ck = latest_checkpoint_copy("norm");
    let dir = ck.parent().unwrap().to_path_buf();
    let png = dir.join("x.png");
    write_png(&png, 32, 32);
    let act = |ck: &Path| {
        let out = ok(
            wog(&["act", "--checkpoint", ck.to_str().unwrap(), "--image", png.to_str().unwrap(), "--prompt", "push"]),
            "wog act",
        );
        serde_json::from_str::<serde_json::Value>(out.trim()).expect("JSON")
    };
    let rows = |v: &serde_json::Value| -> Vec<Vec<f64>> {
        v["actions"]
            .as_array()
            .unwrap()
            .iter()
            .map(|r| r.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect())
            .collect()
    };
    let plain = act(&ck);
    assert_eq!(plain["normalised"], true);
    let norm = serde_json::json!({
        "dataset": "test_ds", "action_key": "action", "mode": "mean_std",
        "stats": { "min": [0.0, 0.0], "max": [1.0, 1.0], "mean": [10.0, -5.0], "std": [2.0, 3.0], "count": [100, 100] }
    });
    std::fs::write(ck.join("norm_stats.json"), norm.to_string()).unwrap();
    let un = act(&ck);
    assert_eq!(un["normalised"], false);
    // The process seeds its RNG identically, so the sampled chunk is the same before un-normalising.
    for (a, b) in rows(&plain).iter().zip(rows(&un)) {
        assert!((a[0] * 2.0 + 10.0 - b[0]).abs() < 1e-4 && (a[1] * 3.0 - 5.0 - b[1]).abs() < 1e-4, "{a:?} -> {b:?}");
    }
    std::fs::write(ck.join("norm_stats.json"), "{\"dataset\": 3}").unwrap();
    let bad = wog(&["act", "--checkpoint", ck.to_str().unwrap(), "--image", png.to_str().unwrap(), "--prompt", "push"]);
    assert!(!bad.status.success());
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(err.contains("norm_stats.json") && err.lines().count() == 1, "one error line naming the file: {err}");
}

#[test]
fn launch_runs_n_ranks_of_this_binary() {
    let out = wog(&["launch", "--nproc", "2", "--", "params", "--model", "configs/models/tiny.toml"]);
    let all = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "wog launch failed: {all}");
    assert!(all.contains("[rank 0]") && all.contains("[rank 1]") && all.contains("trainable policy"), "{all}");
    let bad = wog(&["launch", "--nproc", "2", "--", "dataset", "info", "fixtures/lerobot/does-not-exist"]);
    assert!(!bad.status.success(), "a failing rank must fail the launch");
    assert!(String::from_utf8_lossy(&bad.stderr).contains("rank"), "the error names the rank");
}

#[test]
fn train_eval_only_scores_a_checkpoint_on_held_out_data_and_writes_nothing() {
    let ck = checkpoint();
    let out = tmp("eval-only").join("never-created");
    let (init, set_out) = (format!("run.init_from=\"{}\"", ck.display()), format!("run.out_dir=\"{}\"", out.display()));
    let args = ["train", "--config", "configs/train/stage1.toml", "--eval-only", "--set", &init, "--set", &set_out];
    let args = [&args[..], &["--set", "run.eval_batches=2", "--set", "run.threads=1"]].concat();
    let stdout = ok(wog(&args), "wog train --eval-only");
    let m: serde_json::Value = serde_json::from_str(stdout.trim().lines().last().unwrap()).expect("one JSON line");
    for key in ["flow_from_z", "flow_with_future", "condition_cos_mean", "condition_cos_of_mean"] {
        let v = m[key].as_f64().unwrap_or_else(|| panic!("{key} missing in {m}"));
        assert!(v.is_finite(), "{key} = {v}");
    }
    let floor = m["condition_cos_of_mean"].as_f64().unwrap();
    assert!((-1.0..=1.0).contains(&floor), "a cosine: {floor}");
    assert_eq!(m["condition_cos_per_query"].as_array().map(|a| a.len()), Some(16), "{m}");
    // The two flow losses share τ and noise, so they differ only through the conditions.
    assert_ne!(m["flow_from_z"], m["flow_with_future"], "{m}");
    assert!(!out.exists(), "--eval-only created {}", out.display());
}

/// `wog act --seed 3 --prompt push` on `png` in `dtype`.
fn act_seed3(ck: &Path, png: &Path, dtype: &str) -> Output {
    let (ck, png) = (ck.to_str().unwrap(), png.to_str().unwrap());
    wog(&["act", "--checkpoint", ck, "--image", png, "--prompt", "push", "--seed", "3", "--dtype", dtype])
}

/// The chunk `wog act` printed, row after row.
fn actions(out: Output) -> Vec<f64> {
    serde_json::from_str::<serde_json::Value>(ok(out, "wog act").trim()).unwrap()["actions"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|r| r.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect::<Vec<_>>())
        .collect()
}

/// Issue 15: `wog act` answers through the library's `TrainedPolicy`, and that is the computation `wog act` ran
/// before it existed (the model's seeded sampler, then the checkpoint's un-normalisation): equal to the last bit.
#[test]
fn wog_act_is_the_library_trained_policy_and_the_seeded_sampler() {
    let ck = latest_checkpoint_copy("trained");
    let norm = serde_json::json!({
        "dataset": "test_ds", "action_key": "action", "mode": "mean_std",
        "stats": { "min": [0.0, 0.0], "max": [1.0, 1.0], "mean": [0.5, -0.25], "std": [2.0, 0.5], "count": [9, 9] }
    });
    std::fs::write(ck.join("norm_stats.json"), norm.to_string()).unwrap();
    let png = ck.parent().unwrap().join("x.png");
    write_png(&png, 32, 32);
    let printed: Vec<f32> = actions(act_seed3(&ck, &png, "f32")).into_iter().map(|x| x as f32).collect();

    let img = wog_serve::ImageU8::load(&png).unwrap();
    let obs = wog_serve::Observation { noise_seed: Some(3), ..wog_serve::Observation::new(img.clone(), "push") };
    let policy = wog_policy::TrainedPolicy::load(&ck, "cpu", "f32").unwrap();
    let library = policy.act(&obs).unwrap().data;
    assert_eq!(printed, library, "wog act and TrainedPolicy::act differ");

    // The path spelled out: load, sample with the seed, un-normalise with norm_stats.json.
    let (model, opened) = wog_policy::trained::load_model(&ck, wog_nn::Device::Cpu).unwrap();
    let images = wog_nn::Tensor::from_slice(&img.data).view([1, 32, 32, 3]);
    let raw = model.act_batch_seeded(&images, None, &["push".to_string()], &[3]).unwrap();
    let mut by_hand = Vec::<f32>::try_from(raw.flatten(0, -1)).unwrap();
    wog_policy::ActionNorm::from_checkpoint(&opened).unwrap().unwrap().unnormalise(&mut by_hand).unwrap();
    assert_eq!(library, by_hand, "TrainedPolicy::act is not the seeded sampler + un-normalisation");
    // Not vacuous: another seed gives another chunk.
    let other = policy.act(&wog_serve::Observation { noise_seed: Some(4), ..obs }).unwrap().data;
    assert_ne!(other, library);
}

/// Issue 14: `wog quantize` calibrates a checkpoint's vision tower on frames of a dataset; `--dtype int8` then acts
/// with it (close to f32, and not f32), and refuses a checkpoint without (or with another model's) calibration.
#[test]
fn quantize_calibrates_and_int8_acts_close_to_f32() {
    let ck = latest_checkpoint_copy("int8");
    let dir = ck.parent().unwrap().to_path_buf();
    let ds = dir.join("ds");
    copy_dir(&root().join("fixtures/lerobot/v30_h264"), &ds);
    let png = dir.join("x.png");
    write_png(&png, 32, 32);
    let ck_s = ck.to_str().unwrap();
    let act = |dtype: &str| act_seed3(&ck, &png, dtype);
    let uncalibrated = act("int8");
    assert!(!uncalibrated.status.success(), "int8 without a calibration must fail");
    let err = String::from_utf8_lossy(&uncalibrated.stderr);
    assert!(err.contains("wog quantize") && err.lines().count() == 1, "one line saying how to calibrate: {err}");

    let out = ok(
        wog(&["quantize", "--checkpoint", ck_s, "--dataset", ds.to_str().unwrap(), "--frames", "8"]),
        "wog quantize",
    );
    assert!(out.contains("layers calibrated on 8 frames") && out.contains("relative error"), "{out}");
    let cal: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(ck.join("int8_calibration.json")).unwrap()).unwrap();
    let layers: Vec<String> = cal["layers"].as_object().unwrap().keys().cloned().collect();
    // dinov2-tiny: 2 layers x (query, key, value, output, fc1, fc2).
    assert_eq!(layers.len(), 12, "{layers:?}");

    let (f32_chunk, int8_chunk) = (actions(act("f32")), actions(act("int8")));
    assert_eq!(f32_chunk.len(), int8_chunk.len());
    let diff: f64 = f32_chunk.iter().zip(&int8_chunk).map(|(a, b)| (a - b).powi(2)).sum::<f64>().sqrt();
    let norm: f64 = f32_chunk.iter().map(|a| a * a).sum::<f64>().sqrt();
    assert!(diff > 0.0, "int8 answered exactly the f32 chunk: the int8 layers did not run");
    assert!(diff < 0.1 * norm, "int8 chunk {diff} from f32's (norm {norm})");

    // A calibration that lacks one of the model's layers is refused, naming the layer.
    let mut cal = cal;
    let first = layers[0].clone();
    cal["layers"].as_object_mut().unwrap().remove(&first);
    std::fs::write(ck.join("int8_calibration.json"), cal.to_string()).unwrap();
    let bad = act("int8");
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains(&first), "{}", String::from_utf8_lossy(&bad.stderr));
}
