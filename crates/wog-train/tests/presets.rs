//! Every preset runs 20 steps on the tiny model (small batches, so the file stays fast); what trains and
//! what stays frozen is checked against the objective: the stage presets and ablations on the synthetic
//! task, the encoder sets composed with stage I and stage II, and the human-data strategies on LeRobot
//! mixtures whose datasets are the repo's LeRobot fixture.
mod common;
use common::*;
use std::path::{Path, PathBuf};

/// libtorch's random generator is process-wide: a trainer reseeds it every step, so two tests training in parallel
/// threads perturb each other's random-initialised frozen encoders (seen in CI: a stage-II trainer's frozen encoder
/// fingerprint differed from stage I's). Every test of this file holds this lock.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

/// Test-sized steps and batch for every run of this file.
const SMALL: [&str; 2] = ["run.steps=20", "batch.size=4"];

fn changed(before: &[(String, wog_nn::Tensor)], t: &wog_train::Trainer, prefix: &str) -> (usize, usize) {
    let after = t.policy.vs.variables();
    let all: Vec<_> = before.iter().filter(|(n, _)| n.starts_with(prefix)).collect();
    (all.iter().filter(|(n, v)| !v.equal(&after[n.as_str()])).count(), all.len())
}

#[test]
fn every_preset_trains_what_it_should_and_freezes_the_rest() {
    let _serial = serial();
    let dir = tmp("presets");
    let s1 = dir.join("stage1");
    let mut t = wog_train::Trainer::new(preset("stage1", &s1, &SMALL), false).unwrap();
    let before = wog_nn::params::snapshot(&t.policy.vs);
    t.run().unwrap();
    assert_eq!(
        changed(&before, &t, "future.").0,
        changed(&before, &t, "future.").1,
        "stage1 trains the future encoder"
    );
    assert_eq!(changed(&before, &t, "predictor.").0, 0, "stage1 leaves the predictor");
    let init = format!("run.init_from=\"{}\"", s1.display());
    // (preset, future trains, predictor trains)
    for (name, fut, pred) in [
        ("stage2", false, true),
        ("finetune", false, true),
        ("no-cotrain", false, false),
        ("no-future-encoder-stage2", false, true),
        ("vanilla", false, false),
        ("no-future-encoder", false, true),
    ] {
        let mut sets = SMALL.to_vec();
        if !matches!(name, "vanilla" | "no-future-encoder") {
            sets.push(&init);
        }
        let mut t = wog_train::Trainer::new(preset(name, &dir.join(name), &sets), false).unwrap();
        let before = wog_nn::params::snapshot(&t.policy.vs);
        t.run().unwrap();
        let (f, _) = changed(&before, &t, "future.");
        let (p, np) = changed(&before, &t, "predictor.");
        let (v, nv) = changed(&before, &t, "vlm.");
        assert_eq!(f > 0, fut, "{name}: future encoder changed {f}");
        assert_eq!(p > 0, pred, "{name}: predictor changed {p} of {np}");
        assert!(v > nv / 2, "{name}: the VLM trains ({v} of {nv})");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn stage2_without_a_stage1_checkpoint_fails_before_the_first_step() {
    let _serial = serial();
    let dir = tmp("noinit");
    let e =
        wog_train::Trainer::new(preset("stage2", &dir, &["run.init_from=\"/nonexistent/run\""]), false).err().unwrap();
    assert!(e.to_string().contains("run.init_from"), "{e}");
    let mut c = preset("stage2", &dir, &[]);
    c.run.init_from = None;
    let e = wog_train::Trainer::new(c, false).err().unwrap();
    assert!(e.to_string().contains("stage-I checkpoint"), "{e}");
    let e =
        wog_train::TrainConfig::load(&repo().join("configs/train/stage1.toml"), &["optim.lrr=1".into()]).unwrap_err();
    assert!(e.to_string().contains("lrr"), "{e}");
    let e = wog_train::TrainConfig::load(&repo().join("configs/train/no-such-preset.toml"), &[]).unwrap_err();
    assert!(e.to_string().contains("no-such-preset"), "{e}");
}

/// A run file composing presets through an `extends` list (as a user writes one), loaded with overrides.
fn composed(dir: &Path, name: &str, parents: &[&str], extra: &[&str]) -> wog_train::TrainConfig {
    std::fs::create_dir_all(dir).unwrap();
    let list: Vec<String> =
        parents.iter().map(|p| format!("{:?}", repo().join("configs/train").join(p).display().to_string())).collect();
    let file = dir.join(format!("{name}.toml"));
    std::fs::write(&file, format!("extends = [{}]\nname = {name:?}\n", list.join(", "))).unwrap();
    let mut sets = vec![
        format!("run.out_dir=\"{}\"", dir.join(name).display()),
        "run.threads=2".to_string(),
        "run.eval_every=0".to_string(),
    ];
    sets.extend(extra.iter().map(|s| s.to_string()));
    std::env::set_var("WOG_NO_PROGRESS", "1");
    wog_train::TrainConfig::load(&file, &sets).unwrap()
}

fn names_under(vars: &[(String, wog_nn::Tensor)], prefix: &str) -> std::collections::BTreeSet<String> {
    vars.iter().filter_map(|(n, _)| n.strip_prefix(prefix)?.split('.').next().map(str::to_string)).collect()
}

#[test]
fn encoder_sets_compose_with_the_stages_and_train_only_their_projections() {
    let _serial = serial();
    let dir = tmp("encoder-sets");
    for (set, encs) in
        [("dino", vec!["dino"]), ("dino-siglip", vec!["dino", "siglip"]), ("dino-vae", vec!["dino", "vae"])]
    {
        let want: std::collections::BTreeSet<String> = encs.iter().map(|s| s.to_string()).collect();
        // Stage I with the set: the projection of every encoder of the set (and the Q-Former) trains;
        // the frozen encoders stay bit-identical; the predictor is untouched.
        let c1 = composed(&dir, &format!("s1-{set}"), &["stage1.toml", &format!("encoders/{set}.toml")], &SMALL);
        let mut t = wog_train::Trainer::new(c1, false).unwrap();
        assert_eq!(t.policy.frozen.names(), encs, "{set}: frozen encoders");
        let before = wog_nn::params::snapshot(&t.policy.vs);
        assert_eq!(names_under(&before, "future.proj."), want, "{set}: one projection per encoder");
        let frozen_before = wog_nn::params::fingerprint(&t.policy.frozen.vs);
        assert!(wog_nn::params::snapshot(&t.policy.frozen.vs).iter().all(|(_, v)| !v.requires_grad()));
        let r = t.run().unwrap();
        let after = t.policy.vs.variables();
        for e in &encs {
            let proj: Vec<_> = before.iter().filter(|(n, _)| n.starts_with(&format!("future.proj.{e}."))).collect();
            assert!(
                !proj.is_empty() && proj.iter().all(|(n, v)| !v.equal(&after[n.as_str()])),
                "{set}: proj.{e} trains"
            );
        }
        assert_eq!(changed(&before, &t, "future.qformer.").0, changed(&before, &t, "future.qformer.").1);
        assert_eq!(changed(&before, &t, "predictor.").0, 0, "{set}: stage I leaves the predictor");
        assert_eq!(wog_nn::params::fingerprint(&t.policy.frozen.vs), frozen_before, "{set}: frozen encoders changed");
        assert!(r.losses.iter().all(|l| l.is_finite()));

        // Stage II with the same set, from that checkpoint: the future encoder stays, the predictor trains.
        let init = format!("run.init_from=\"{}\"", dir.join(format!("s1-{set}")).display());
        let c2 = composed(
            &dir,
            &format!("s2-{set}"),
            &["stage2.toml", &format!("encoders/{set}.toml")],
            &[SMALL[0], SMALL[1], &init],
        );
        let mut t = wog_train::Trainer::new(c2, false).unwrap();
        let before = wog_nn::params::snapshot(&t.policy.vs);
        t.run().unwrap();
        assert_eq!(changed(&before, &t, "future.").0, 0, "{set}: stage II keeps the future encoder");
        let (p, np) = changed(&before, &t, "predictor.");
        assert!(p > np / 2, "{set}: stage II trains the predictor ({p} of {np})");
        assert_eq!(wog_nn::params::fingerprint(&t.policy.frozen.vs), frozen_before, "{set}: frozen encoders changed");
    }
    // The paper-size sets name the registry's paper architectures (counted, not allocated).
    for (set, archs) in [
        ("dino", vec!["dinov2-vitl14-reg4"]),
        ("dino-siglip", vec!["dinov2-vitl14-reg4", "siglip-so400m-14"]),
        ("dino-vae", vec!["dinov2-vitl14-reg4", "wan-vae-2.1"]),
    ] {
        let mut c =
            composed(&dir, &format!("paper-{set}"), &["stage1.toml", &format!("encoders/paper/{set}.toml")], &[]);
        c.model = wog_train::config::ModelRef::Path(repo().join("configs/models/paper.toml"));
        let pc = c.policy_config().unwrap();
        assert_eq!(pc.future.encoders.iter().map(|e| e.arch.as_str()).collect::<Vec<_>>(), archs);
        assert!(
            wog_model::params::count_params(&pc).unwrap().frozen > 300_000_000,
            "{set}: paper-size frozen encoders"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn the_vae_of_dino_vae_sees_the_current_frame_first() {
    let _serial = serial();
    let dir = tmp("vae-current");
    let c = composed(&dir, "s1-dino-vae", &["stage1.toml", "encoders/dino-vae.toml"], &[]);
    let pc = c.policy_config().unwrap();
    let frozen = wog_model::encoders::FrozenEncoders::for_policy(&pc, wog_nn::Device::Cpu, 0).unwrap();
    let opts = (wog_nn::Kind::Float, wog_nn::Device::Cpu);
    wog_nn::manual_seed(7);
    let (cur_a, cur_b) = (wog_nn::Tensor::rand([2, 3, 32, 32], opts), wog_nn::Tensor::rand([2, 3, 32, 32], opts));
    let future = wog_nn::Tensor::rand([2, 4, 3, 32, 32], opts);
    let fa = frozen.features(&cur_a, &future).unwrap();
    let fb = frozen.features(&cur_b, &future).unwrap();
    // [b, 1 + F/4 = 2 latent frames, tokens, 16]: the first latent frame is the current frame's.
    assert_eq!(fa[1].size()[..2], [2, 2]);
    assert!(fa[0].equal(&fb[0]), "DINO sees only the future frames");
    let diff = |a: &wog_nn::Tensor, b: &wog_nn::Tensor| f64::try_from((a - b).abs().max()).unwrap();
    assert!(diff(&fa[1].narrow(1, 0, 1), &fb[1].narrow(1, 0, 1)) > 1e-4, "the VAE's first latent is the current frame");
    // A causal VAE: the last future frame does not reach the first latent frame, only the second.
    let later = future.copy();
    let _ = later.narrow(1, 3, 1).fill_(0.5);
    let fc = frozen.features(&cur_a, &later).unwrap();
    assert!(fa[1].narrow(1, 0, 1).equal(&fc[1].narrow(1, 0, 1)), "latent 0 depends on the current frame only");
    assert!(diff(&fa[1].narrow(1, 1, 1), &fc[1].narrow(1, 1, 1)) > 1e-4);
    let _ = std::fs::remove_dir_all(&dir);
}

/// A data root where every dataset path of the four human-data mixtures is the LeRobot fixture.
fn fixture_data_root(dir: &Path) -> PathBuf {
    let root = dir.join("oxe");
    std::fs::create_dir_all(&root).unwrap();
    let fixture = repo().join("fixtures/lerobot/v30_png");
    for m in ["oxe_wog", "oxe_wog_human", "oxe_wog_human_annotated", "oxe_wog_human_va"] {
        let mix = wog_data::Mixture::load(&repo().join(format!("configs/mixtures/{m}.toml"))).unwrap();
        for d in &mix.config.datasets {
            let link = root.join(d.path.as_ref().unwrap());
            if !link.exists() {
                std::os::unix::fs::symlink(&fixture, &link).unwrap();
            }
        }
    }
    root
}

#[test]
fn human_data_strategies_mask_the_action_loss_of_unannotated_videos_only() {
    let _serial = serial();
    // The presets' mixture paths are relative to the repo root, where `wog train` runs.
    std::env::set_current_dir(repo()).unwrap();
    let dir = tmp("human");
    let root = fixture_data_root(&dir);
    // The fixture's actions are 4-D; the loader runs in-process with one worker.
    let data = [
        format!("data.data_root=\"{}\"", root.display()),
        "model_patch.head.action_dim=4".to_string(),
        "data.loader.workers=1".to_string(),
        "data.loader.prefetch=1".to_string(),
    ];
    let sets = |init: Option<&str>| {
        let mut v: Vec<String> = SMALL.iter().map(|s| s.to_string()).chain(data.iter().cloned()).collect();
        if let Some(i) = init {
            v.push(format!("run.init_from=\"{}\"", dir.join(i).display()));
        }
        v
    };
    // (preset, init, future trains, predictor trains, datasets with actions masked)
    for (name, init, fut, pred, unannotated) in [
        ("va-stage1", None, true, false, vec![]),
        ("va-stage2", Some("va-stage1"), false, true, vec!["Human Manip. Data (unannotated)"]),
        ("v-stage1", None, true, false, vec![]),
        ("v-stage2", Some("v-stage1"), false, true, vec!["Human Manip. Data"]),
    ] {
        let s = sets(init);
        let s: Vec<&str> = s.iter().map(String::as_str).collect();
        let cfg = preset(&format!("human/{name}"), &dir.join(name), &s);
        // The source: every sample of an unannotated dataset has its actions masked, all others not.
        let mut src = wog_train::data::open_source(&cfg.data, 0, 16, None).unwrap();
        let names = src.dataset_names();
        let annotated_human = names.iter().any(|n| n == "Human Manip. Data (annotated)");
        assert_eq!(annotated_human, name.starts_with("va-"), "{name}: {names:?}");
        for _ in 0..4 {
            let b = src.next_batch(16).unwrap();
            for (i, &d) in b.dataset.iter().enumerate() {
                let masked = unannotated.contains(&names[d].as_str());
                assert_eq!(b.has_actions[i] == 0.0, masked, "{name}: sample of {}", names[d]);
                if masked {
                    assert!(b.action_mask[i * 16..(i + 1) * 16].iter().all(|&m| m == 0.0));
                }
            }
        }
        drop(src);
        let mut t = wog_train::Trainer::new(cfg, false).unwrap();
        let before = wog_nn::params::snapshot(&t.policy.vs);
        let r = t.run().unwrap();
        let (f, nf) = changed(&before, &t, "future.");
        let (p, _) = changed(&before, &t, "predictor.");
        assert_eq!(f == nf, fut, "{name}: future encoder changed {f} of {nf}");
        assert_eq!(f == 0, !fut, "{name}: future encoder changed {f} of {nf}");
        assert_eq!(p > 0, pred, "{name}: predictor changed {p}");
        assert!(r.losses.iter().all(|l| l.is_finite()), "{name}: {:?}", r.losses);
        // The human share of the mixture shows in the metrics.
        let rows = wog_train::metrics::read(&r.metrics).unwrap();
        let human: f64 = rows
            .iter()
            .filter_map(|r| r["dataset_share"].as_object())
            .flat_map(|m| m.iter().filter(|(k, _)| k.starts_with("Human")).map(|(_, v)| v.as_f64().unwrap()))
            .sum();
        // Strategy (2) has no human data in stage I at all.
        assert_eq!(human > 0.0, name != "v-stage1", "{name}: human share {human} over 20 steps");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// Issue 13: Meta-World action-free videos (sim/metaworld/gen_demos.py --action-free: no `action` column at all)
/// mixed with labelled demos. The videos' samples carry no action supervision — their flow loss does not move
/// whatever their actions are — while the labelled ones do, and the mixture trains stage I (labelled) then
/// stage II (both: the videos feed the condition loss).
#[test]
fn action_free_metaworld_videos_carry_no_action_loss_and_the_mixture_trains() {
    let _serial = serial();
    let dir = tmp("action-free");
    std::fs::create_dir_all(&dir).unwrap();
    let fixtures = repo().join("fixtures/metaworld");
    let mix = |name: &str, videos: bool| {
        let mut text = format!(
            "name = \"{name}\"\nmode = \"weights\"\n\n[[datasets]]\nname = \"demos\"\npath = \"labelled\"\nweight = 0.5\n"
        );
        if videos {
            text += "\n[[datasets]]\nname = \"videos\"\npath = \"action_free\"\nweight = 0.5\nhas_actions = false\n";
        }
        let p = dir.join(format!("{name}.toml"));
        std::fs::write(&p, text).unwrap();
        p
    };
    let data = |m: &Path| {
        vec![
            format!("data.mixture=\"{}\"", m.display()),
            format!("data.data_root=\"{}\"", fixtures.display()),
            "data.sample.image_key=\"observation.image\"".into(),
            "data.sample.action_key=\"action\"".into(),
            "data.sample.image_size=[32, 32]".into(),
            "data.loader.workers=1".into(),
            "data.loader.prefetch=1".into(),
            "model_patch.head.action_dim=4".into(),
            "run.steps=4".into(),
            "batch.size=8".into(),
        ]
    };
    let s1 = data(&mix("demos", false));
    let s1: Vec<&str> = s1.iter().map(String::as_str).collect();
    // The human-data presets (LeRobot mixtures): stage I on the labelled demos, stage II on demos + videos.
    wog_train::Trainer::new(preset("human/va-stage1", &dir.join("stage1"), &s1), false).unwrap().run().unwrap();
    let mut s2 = data(&mix("demos-and-videos", true));
    s2.push(format!("run.init_from=\"{}\"", dir.join("stage1").display()));
    let s2: Vec<&str> = s2.iter().map(String::as_str).collect();
    let cfg = preset("human/v-stage2", &dir.join("stage2"), &s2);
    let mut src = wog_train::data::open_source(&cfg.data, 0, 16, None).unwrap();
    let names = src.dataset_names();
    let video = names.iter().position(|n| n == "videos").unwrap();
    let mut b = src.next_batch(16).unwrap();
    while !(b.dataset.contains(&video) && b.dataset.iter().any(|&d| d != video)) {
        b = src.next_batch(16).unwrap();
    }
    let h = b.horizon * b.action_dim;
    for (i, &d) in b.dataset.iter().enumerate() {
        assert_eq!(b.has_actions[i] == 0.0, d == video, "sample {i} of {}", names[d]);
        if d == video {
            assert!(b.action_mask[i * b.horizon..(i + 1) * b.horizon].iter().all(|&m| m == 0.0));
        }
    }
    drop(src);
    let mut t = wog_train::Trainer::new(cfg, false).unwrap();
    let obj = wog_model::Objective::stage2();
    // The flow loss of the same batch, same noise and tau (reseeded), with some rows' actions replaced.
    let flow = |hb: &wog_train::data::HostBatch| {
        wog_nn::manual_seed(5);
        let out = wog_nn::no_grad(|| t.policy.loss(&hb.to_policy_batch(wog_nn::Device::Cpu), &obj)).unwrap();
        f64::try_from(&out.flow).unwrap()
    };
    let perturbed = |rows_of: &dyn Fn(usize) -> bool| {
        let mut p = b.rows(0, b.batch);
        for (i, &d) in b.dataset.iter().enumerate() {
            if rows_of(d) {
                p.actions[i * h..(i + 1) * h].iter_mut().for_each(|a| *a = 25.0);
            }
        }
        p
    };
    let base = flow(&b);
    let videos_changed = flow(&perturbed(&|d| d == video));
    let demos_changed = flow(&perturbed(&|d| d != video));
    assert_eq!(base, videos_changed, "the action-free samples' actions reach the flow loss");
    assert!((demos_changed - base).abs() > 1.0, "the labelled samples' actions do not: {base} vs {demos_changed}");
    let before = wog_nn::params::snapshot(&t.policy.vs);
    let r = t.run().unwrap();
    assert!(r.losses.iter().all(|l| l.is_finite()), "{:?}", r.losses);
    let (p, np) = changed(&before, &t, "predictor.");
    assert!(p > np / 2, "stage II trains the predictor on the mixture ({p} of {np})");

    // Videos alone (the condition-space diagnostics on held-out videos): no source gives an action width, so
    // the run is refused unless `data.sample.action_dim` names the head's; then every action is a masked zero.
    let only = dir.join("videos-only.toml");
    std::fs::write(
        &only,
        "name = \"videos\"\nmode = \"weights\"\n\n[[datasets]]\nname = \"videos\"\npath = \"action_free\"\nhas_actions = false\nweight = 1.0\n",
    )
    .unwrap();
    let mut sets = data(&only);
    sets.push(format!("run.init_from=\"{}\"", dir.join("stage1").display()));
    let refs: Vec<&str> = sets.iter().map(String::as_str).collect();
    let e = wog_train::Trainer::new(preset("human/v-stage2", &dir.join("only"), &refs), false).err().unwrap();
    assert!(e.to_string().contains("expects [16, 4]"), "{e}");
    sets.push("data.sample.action_dim=4".into());
    let refs: Vec<&str> = sets.iter().map(String::as_str).collect();
    let cfg = preset("human/v-stage2", &dir.join("only"), &refs);
    let mut src = wog_train::data::open_source(&cfg.data, 0, 8, None).unwrap();
    let b = src.next_batch(8).unwrap();
    assert_eq!((b.action_dim, b.has_actions.iter().sum::<f32>()), (4, 0.0));
    assert!(b.actions.iter().all(|&a| a == 0.0) && b.action_mask.iter().all(|&m| m == 0.0));
    drop(src);
    let r = wog_train::Trainer::new(cfg, false).unwrap().run().unwrap();
    assert!(r.losses.iter().all(|l| l.is_finite()), "{:?}", r.losses);
    let _ = std::fs::remove_dir_all(&dir);
}
