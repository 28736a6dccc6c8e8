//! The error cases fail before the first step (in `TrainConfig::load` or `Trainer::new`, which
//! run nothing) with one line naming what to fix: a mistyped key (on the command line, in a preset file,
//! in a model patch), an unknown preset (also inside an `extends` list), a missing stage-I checkpoint,
//! an encoder set whose cached features are missing, and a bad dtype.
mod common;
use common::*;
use std::path::Path;

fn one_line(e: impl std::fmt::Display, wants: &[&str]) {
    let s = e.to_string();
    eprintln!("{s}");
    assert!(!s.trim().contains('\n'), "more than one line: {s}");
    for w in wants {
        assert!(s.contains(w), "`{s}` does not name `{w}`");
    }
}

fn write(dir: &Path, name: &str, text: &str) -> std::path::PathBuf {
    std::fs::create_dir_all(dir).unwrap();
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p
}

fn train_dir() -> std::path::PathBuf {
    repo().join("configs/train")
}

#[test]
fn mistyped_keys_and_unknown_presets_fail_with_one_line() {
    let dir = tmp("errors-keys");
    let t = train_dir();
    // On the command line, in a preset file, in a section name, inside model_patch.
    let e = wog_train::TrainConfig::load(&t.join("stage1.toml"), &["optim.lrr=1".into()]).unwrap_err();
    one_line(e, &["lrr"]);
    let f = write(&dir, "typo.toml", &format!("extends = {:?}\n[optim]\nwarmup = 5\n", t.join("stage1.toml")));
    one_line(wog_train::TrainConfig::load(&f, &[]).unwrap_err(), &["warmup", "typo.toml"]);
    let f = write(&dir, "section.toml", &format!("extends = {:?}\n[optimiser]\nlr = 1.0\n", t.join("stage1.toml")));
    one_line(wog_train::TrainConfig::load(&f, &[]).unwrap_err(), &["optimiser"]);
    let c = wog_train::TrainConfig::load(&t.join("stage1.toml"), &["model_patch.future.encoderz=[]".into()]).unwrap();
    one_line(wog_train::Trainer::new(c, false).err().unwrap(), &["encoderz"]);
    // An unknown preset, named directly or inside an extends list.
    one_line(wog_train::TrainConfig::load(&t.join("stage3.toml"), &[]).unwrap_err(), &["stage3.toml", "stage2"]);
    // Names without `.toml` in an extends list are the preset files (and a wrong one lists the right ones).
    let f =
        write(&dir, "short.toml", &format!("extends = [{:?}, {:?}]\n", t.join("stage1"), t.join("encoders/dino-vae")));
    let c = wog_train::TrainConfig::load(&f, &[]).unwrap();
    assert_eq!(c.policy_config().unwrap().future.encoders.len(), 2);
    let f = write(&dir, "short-bad.toml", &format!("extends = [{:?}]\n", t.join("encoders/dino-sig")));
    one_line(wog_train::TrainConfig::load(&f, &[]).unwrap_err(), &["dino-sig.toml", "dino-siglip"]);
    let f = write(
        &dir,
        "bad-extends.toml",
        &format!("extends = [{:?}, {:?}]\n", t.join("stage1.toml"), t.join("encoders/dino-vea.toml")),
    );
    one_line(wog_train::TrainConfig::load(&f, &[]).unwrap_err(), &["dino-vea.toml"]);
    // An encoder set naming an architecture the registry does not know.
    let c = wog_train::TrainConfig::load(
        &t.join("stage1.toml"),
        &["model_patch.future.encoders=[{name=\"dino\", arch=\"dinov3-tiny\"}]".into()],
    )
    .unwrap();
    one_line(wog_train::Trainer::new(c, false).err().unwrap(), &["dinov3-tiny", "dinov2-tiny"]);
    // A dtype the trainer does not train in.
    let c = preset("stage1", &dir.join("run"), &["run.dtype=\"f16\""]);
    one_line(wog_train::Trainer::new(c, false).err().unwrap(), &["run.dtype", "bf16"]);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn stage2_without_its_stage1_checkpoint_fails_with_one_line() {
    let dir = tmp("errors-init");
    let c = preset("stage2", &dir.join("run"), &["run.init_from=\"/nonexistent/stage1\""]);
    one_line(wog_train::Trainer::new(c, false).err().unwrap(), &["run.init_from", "/nonexistent/stage1"]);
    // The preset's default path (runs/stage1) when no stage I ran there, for every stage-II preset.
    for name in ["stage2", "no-cotrain", "no-future-encoder-stage2", "finetune", "human/va-stage2", "human/v-stage2"] {
        let mut c = preset(name, &dir.join("run"), &[]);
        c.run.init_from = Some(dir.join("never-trained"));
        one_line(wog_train::Trainer::new(c, false).err().unwrap(), &["run.init_from", "never-trained"]);
    }
    assert!(!dir.join("run").exists(), "nothing was written before failing");
}

#[test]
fn an_encoder_set_whose_cached_features_are_missing_fails_with_one_line() {
    // A copy of the LeRobot fixture (the cache would live inside the dataset; nothing has built one).
    let dir = tmp("errors-cache");
    let ds = dir.join("ds");
    copy_dir(&repo().join("fixtures/lerobot/v30_png"), &ds);
    // The data table goes in the run file: a preset table whose `kind` changes replaces the old one whole.
    let data = format!(
        "[data]\nkind = \"lerobot\"\ndataset = {:?}\nfeature_cache = true\n[data.sample]\nimage_size = [32, 32]\n[data.loader]\nworkers = 1\n",
        ds.display().to_string()
    );
    let cfg = |set: &str| {
        let parents =
            format!("{:?}, {:?}", train_dir().join("stage1.toml"), train_dir().join(format!("encoders/{set}.toml")));
        let f = write(&dir, &format!("{set}.toml"), &format!("extends = [{parents}]\n{data}"));
        let sets = [format!("run.out_dir=\"{}\"", dir.join("run").display()), "model_patch.head.action_dim=4".into()];
        wog_train::TrainConfig::load(&f, &sets).unwrap()
    };
    // dino: its cache for this encoder's weights was never built; the line says how to build it.
    one_line(wog_train::Trainer::new(cfg("dino"), false).err().unwrap(), &["feature cache", "wog cache build"]);
    // dino-siglip / dino-vae: the cache holds one per-frame encoder's features only.
    for set in ["dino-siglip", "dino-vae"] {
        one_line(wog_train::Trainer::new(cfg(set), false).err().unwrap(), &["data.feature_cache", "one per-frame"]);
    }
    // Augmentation over cached features needs cached views, and cached views need the augmentation; a run asking
    // for views nobody built is told the --views command.
    let cur = |extra: &[&str]| {
        let f = dir.join("dino.toml");
        let mut sets =
            vec![format!("run.out_dir=\"{}\"", dir.join("run").display()), "model_patch.head.action_dim=4".into()];
        sets.push("data.cache_current_frame=true".into());
        sets.extend(extra.iter().map(|s| s.to_string()));
        wog_train::Trainer::new(wog_train::TrainConfig::load(&f, &sets).unwrap(), false).err().unwrap()
    };
    one_line(cur(&["data.loader.augment.enabled=true"]), &["data.loader.augment", "data.cache_views", "--views"]);
    one_line(cur(&["data.cache_views=4"]), &["data.cache_views", "data.loader.augment.enabled"]);
    one_line(
        cur(&["data.cache_views=4", "data.loader.augment.enabled=true", "data.loader.augment.apply_to_future=true"]),
        &["apply_to_future"],
    );
    assert!(!dir.join("run").exists(), "nothing was written before failing");
    let _ = std::fs::remove_dir_all(&dir);
}
