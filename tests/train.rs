//! Training on a tiny generated dataset: IL lowers the loss, RL changes the policy, and a
//! resumed run is bit-identical to an uninterrupted one.

mod common;

use indicatif::ProgressBar;
use marvin::model::{self, Marvin};
use marvin::objective::Objective;
use marvin::train::{self, Mode, TrainConfig};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

/// One tiny dataset on disk for every test of this file.
fn dataset_dir() -> &'static Path {
    static DIR: OnceLock<tempfile::TempDir> = OnceLock::new();
    DIR.get_or_init(|| {
        let nets = tempfile::tempdir().expect("tempdir");
        let out = tempfile::tempdir().expect("tempdir");
        common::tiny_dataset(nets.path(), out.path());
        out
    })
    .path()
}

fn config(mode: Mode, out: PathBuf, epochs: usize) -> TrainConfig {
    TrainConfig {
        mode,
        dataset: dataset_dir().to_path_buf(),
        out,
        epochs,
        batch: 6,
        val_every: 1000,
        val_episodes: 2,
        checkpoint_every: 2,
        lr: 3e-3,
        ..TrainConfig::default()
    }
}

/// A fresh network of `config`, saved as `dir/name.safetensors` (an `--init` file).
fn saved_net(dir: &Path, name: &str, config: model::ModelConfig) -> (Marvin, PathBuf) {
    let m = Marvin::new(config, candle_core::DType::F32, &candle_core::Device::Cpu).unwrap();
    let path = dir.join(format!("{name}.safetensors"));
    model::save(&m, &path, &[]).unwrap();
    (m, path)
}

/// The routes `m` drives greedily (at `iterations`, default its own K) on the episode
/// `val_episode(seed)`.
fn greedy_routes(m: &Marvin, iterations: Option<usize>, seed: u64) -> Vec<Vec<usize>> {
    let (g, setup) = val_episode(seed);
    let opts = model::PolicyOptions {
        iterations,
        ..model::PolicyOptions::default()
    };
    let mut p = model::MarvinPolicy::new(m.clone(), opts);
    let env = marvin::env::Env::new(&g, setup).unwrap();
    env.run(&mut p, marvin::env::Execution::Sync)
        .unwrap()
        .routes
}

/// The first validation graph of the tiny dataset with a drawn episode (2 vehicles).
fn val_episode(seed: u64) -> (marvin::env::graph::EnvGraph, marvin::env::EpisodeSetup) {
    let ds = marvin::dataset::read(dataset_dir()).unwrap();
    let g = marvin::env::graph::EnvGraph::from_record(&ds.split(marvin::dataset::Split::Val)[0]);
    let setup = marvin::env::EpisodeSetup::draw(
        &g,
        2,
        marvin::env::passes::PassDist::Uniform(3),
        &marvin::traffic::MacroModel::default(),
        &mut <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(seed),
    )
    .unwrap();
    (g, setup)
}

fn params(m: &Marvin) -> Vec<f32> {
    m.named_vars()
        .iter()
        .flat_map(|(_, v)| v.flatten_all().unwrap().to_vec1::<f32>().unwrap())
        .collect()
}

#[test]
fn imitation_lowers_the_loss() {
    let run = tempfile::tempdir().unwrap();
    let cfg = config(Mode::Il, run.path().to_path_buf(), 24);
    let s = train::train(
        &cfg,
        train::Launch::Start,
        &ProgressBar::hidden(),
        &marvin::viz::Plotters,
    )
    .expect("trains");
    let first: f64 = s.metrics[..4].iter().map(|m| m.per_decision).sum::<f64>() / 4.0;
    let last: f64 = s.metrics[20..].iter().map(|m| m.per_decision).sum::<f64>() / 4.0;
    assert!(last < first * 0.9, "loss per decision {first} -> {last}");
    for f in train::RUN_FILES {
        assert!(run.path().join(f).exists(), "{f} missing");
    }
    assert!(train::cache::cache_path(dataset_dir(), 0, cfg.objective).exists());
    let csv = std::fs::read_to_string(run.path().join("metrics.csv")).unwrap();
    assert_eq!(csv.lines().count(), 25);
}

#[test]
fn reinforcement_changes_the_policy() {
    for baseline in [
        train::Baseline::Batch,
        train::Baseline::Greedy,
        train::Baseline::Samples,
    ] {
        reinforcement_moves(baseline);
    }
}

fn reinforcement_moves(baseline: train::Baseline) {
    let run = tempfile::tempdir().unwrap();
    let cfg = TrainConfig {
        baseline,
        ..config(Mode::Rl, run.path().to_path_buf(), 3)
    };
    let init = Marvin::new(
        cfg.model.clone(),
        candle_core::DType::F32,
        &candle_core::Device::Cpu,
    )
    .unwrap();
    train::train(
        &cfg,
        train::Launch::Start,
        &ProgressBar::hidden(),
        &marvin::viz::Plotters,
    )
    .expect("trains");
    let (after, _) = model::load(&run.path().join("last.safetensors")).unwrap();
    let (a, b) = (params(&init), params(&after));
    let moved = a.iter().zip(&b).filter(|(x, y)| x != y).count();
    assert!(
        moved > a.len() / 2,
        "{baseline:?}: only {moved} of {} parameters moved",
        a.len()
    );
}

#[test]
fn resume_is_identical_to_an_uninterrupted_run() {
    for mode in [Mode::Il, Mode::Rl, Mode::Dagger] {
        let straight = tempfile::tempdir().unwrap();
        train::train(
            &config(mode, straight.path().to_path_buf(), 4),
            train::Launch::Start,
            &ProgressBar::hidden(),
            &marvin::viz::Plotters,
        )
        .unwrap();
        let split = tempfile::tempdir().unwrap();
        train::train(
            &config(mode, split.path().to_path_buf(), 2),
            train::Launch::Start,
            &ProgressBar::hidden(),
            &marvin::viz::Plotters,
        )
        .unwrap();
        let s = train::train(
            &config(mode, split.path().to_path_buf(), 4),
            train::Launch::Resume,
            &ProgressBar::hidden(),
            &marvin::viz::Plotters,
        )
        .unwrap();
        assert_eq!(s.epochs, 4);
        let (a, _) = model::load(&straight.path().join("last.safetensors")).unwrap();
        let (b, _) = model::load(&split.path().join("last.safetensors")).unwrap();
        assert_eq!(params(&a), params(&b), "{mode:?}: resumed run differs");
        let (_, sa) =
            train::load_checkpoint(&straight.path().join("checkpoint.safetensors")).unwrap();
        let (_, sb) = train::load_checkpoint(&split.path().join("checkpoint.safetensors")).unwrap();
        assert_eq!(sa.adam.step, sb.adam.step);
        let csv = std::fs::read_to_string(split.path().join("metrics.csv")).unwrap();
        assert_eq!(
            csv.lines().count(),
            5,
            "metrics rows are not duplicated on resume"
        );
    }
}

#[test]
fn retire_head_fine_tunes_from_weights_without_it() {
    // Weights without the head (as shipped before it existed) + --retire: every shared
    // parameter is the init's, the head is new, and IL (teacher retirements are decisions) and
    // RL (sampled retirements) both move it.
    let dir = tempfile::tempdir().unwrap();
    let (plain, init) = saved_net(
        dir.path(),
        "plain",
        model::ModelConfig {
            seed: 11,
            ..model::ModelConfig::default()
        },
    );
    let head = |m: &Marvin| {
        let w = model::weights::named(m, "ret.w").expect("a retire head");
        w.flatten_all().unwrap().to_vec1::<f32>().unwrap()
    };
    let mut cfg = config(Mode::Il, dir.path().join("zero"), 1);
    cfg.init = Some(init.clone());
    cfg.model.retire = true;
    let start = train::initial_network(&cfg).expect("the network a run starts from");
    assert!(start.has_retire());
    let shared = |m: &Marvin| -> Vec<f32> {
        m.named_vars()
            .iter()
            .filter(|(n, _)| !n.starts_with("ret."))
            .flat_map(|(_, v)| v.flatten_all().unwrap().to_vec1::<f32>().unwrap())
            .collect()
    };
    assert_eq!(shared(&start), params(&plain));
    for mode in [Mode::Il, Mode::Rl] {
        // Retiring is part of the fleet-hours objective. Under the paper's protocol it is open
        // only where fewer segments are unmapped than vehicles work, so with one vehicle never:
        // the head gets no gradient and must not move. With two, IL's teacher retires a vehicle
        // in those end states on these graphs.
        let cases = [
            (Objective::FleetHours, 2, true),
            (Objective::Paper, 1, false),
        ];
        let il_only = [(Objective::Paper, 2, true)];
        let extra: &[_] = if mode == Mode::Il { &il_only } else { &[] };
        for &(objective, agents, moves) in cases.iter().chain(extra) {
            let name = format!("{mode:?}-{objective}-{agents}");
            let mut cfg = config(mode, dir.path().join(name), 4);
            cfg.init = Some(init.clone());
            cfg.model.retire = true;
            cfg.objective = objective;
            cfg.agents = agents;
            train::train(
                &cfg,
                train::Launch::Start,
                &ProgressBar::hidden(),
                &marvin::viz::Plotters,
            )
            .expect("trains");
            let (after, _) = model::load(&cfg.out.join("last.safetensors")).unwrap();
            let (a, b) = (head(&start), head(&after));
            let moved = a.iter().zip(&b).any(|(x, y)| x != y);
            assert_eq!(
                moved, moves,
                "{mode:?}, {objective}, {agents} vehicles: did the retire head move?"
            );
        }
    }
}

#[test]
fn paper_input_weights_fine_tune_into_a_home_network() {
    // Weights of the paper's ten columns (the `paper` inputs) given to a run with the default
    // home inputs start that run as their own function: every parameter copied, the encoder's
    // home row zero. The reverse drops a column and is refused.
    let dir = tempfile::tempdir().unwrap();
    let (paper, init) = saved_net(
        dir.path(),
        "paper",
        model::ModelConfig {
            seed: 12,
            inputs: model::Inputs::Paper,
            ..model::ModelConfig::default()
        },
    );
    let mut cfg = config(Mode::Il, dir.path().join("home"), 1);
    cfg.init = Some(init.clone());
    assert_eq!(cfg.model.inputs, model::Inputs::Home);
    let start = train::initial_network(&cfg).expect("the network a run starts from");
    model::save(&start, &dir.path().join("home.safetensors"), &[]).unwrap();
    assert_eq!(start.config.inputs, model::Inputs::Home);
    let enc = |m: &Marvin| {
        let w = model::weights::named(m, "enc.w").expect("encoder");
        w.to_vec2::<f32>().unwrap()
    };
    let (old, new) = (enc(&paper), enc(&start));
    let f = marvin::env::NODE_FEATURES;
    assert_eq!(new.len(), old.len() + 1);
    assert_eq!(new[..f], old[..f]);
    assert!(new[f].iter().all(|&x| x == 0.0), "home row {:?}", new[f]);
    assert_eq!(new[f + 1..], old[f..]);
    let rest = |m: &Marvin| -> Vec<f32> {
        m.named_vars()
            .iter()
            .filter(|(n, _)| n != "enc.w")
            .flat_map(|(_, v)| v.flatten_all().unwrap().to_vec1::<f32>().unwrap())
            .collect()
    };
    assert_eq!(rest(&start), rest(&paper));
    let mut back = config(Mode::Il, dir.path().join("paper-again"), 1);
    back.init = Some(dir.path().join("home.safetensors"));
    back.model.inputs = model::Inputs::Paper;
    let e = train::train(
        &back,
        train::Launch::Start,
        &ProgressBar::hidden(),
        &marvin::viz::Plotters,
    )
    .expect_err("a home network cannot lose its column");
    assert!(
        e.to_string().contains("the home inputs (11 columns)"),
        "{e}"
    );
}

/// Fleet-hours episodes with 2 vehicles on `graphs` (episode i drawn with seed i), episode i
/// labelled by `teacher(i)`.
fn expert_slots(
    graphs: &[marvin::env::graph::EnvGraph],
    teacher: impl Fn(usize) -> marvin::train::rollout::Teacher,
) -> Vec<marvin::train::rollout::Slot<'_>> {
    use rand::SeedableRng;
    let traffic = marvin::traffic::MacroModel::default();
    graphs
        .iter()
        .enumerate()
        .map(|(i, g)| {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(i as u64);
            marvin::train::rollout::Slot {
                graph: g,
                setup: marvin::env::EpisodeSetup::draw(
                    g,
                    2,
                    marvin::env::passes::PassDist::Uniform(3),
                    &traffic,
                    &mut rng,
                )
                .unwrap(),
                teacher: teacher(i),
                objective: marvin::objective::Objective::FleetHours,
            }
        })
        .collect()
}

/// Rolls `slots` out as a trainee reading `features` columns that always does what its expert
/// says (every decision must have a label; `check` sees each request first): each episode's
/// cost, the decisions and how many of them were retirements.
fn follow_experts(
    slots: &[marvin::train::rollout::Slot<'_>],
    features: usize,
    check: impl Fn(&marvin::train::rollout::Ask),
) -> (Vec<f64>, usize, usize) {
    use marvin::train::rollout::{rollout, RETIRE};
    let (mut decisions, mut retired) = (0, 0);
    let results = rollout(slots, true, features, |asks| {
        Ok(asks
            .iter()
            .map(|a| {
                check(a);
                let t = a.target.expect("the expert labels every decision");
                decisions += 1;
                retired += usize::from(t == RETIRE);
                t
            })
            .collect())
    })
    .unwrap();
    (
        results.iter().map(|r| r.cost_h).collect(),
        decisions,
        retired,
    )
}

/// Cost of `policy`'s own episode on `slot`.
fn own_episode(
    slot: &marvin::train::rollout::Slot<'_>,
    policy: &mut dyn marvin::policy::Policy,
) -> f64 {
    marvin::env::Env::new(slot.graph, slot.setup.clone())
        .unwrap()
        .with_objective(slot.objective)
        .run(policy, marvin::env::Execution::Sync)
        .unwrap()
        .cost_h
}

/// Each of `costs` is the cost of the re-planning solver's own episode on its slot (episode i
/// solved with seed 40 + i, as [`replan_slots`] labels it).
fn same_as_replanning(slots: &[marvin::train::rollout::Slot<'_>], costs: &[f64]) {
    for (i, (slot, &cost)) in slots.iter().zip(costs).enumerate() {
        let own = own_episode(slot, &mut marvin::policy::Replan::new(40 + i as u64));
        assert_eq!(cost, own, "graph {i}");
    }
}

/// Fleet-hours episodes on every training graph, labelled by the re-planning solver (episode i
/// with seed 40 + i).
fn replan_slots(graphs: &[marvin::env::graph::EnvGraph]) -> Vec<marvin::train::rollout::Slot<'_>> {
    expert_slots(graphs, |i| marvin::train::rollout::Teacher::Replan {
        seed: 40 + i as u64,
    })
}

#[test]
fn dagger_expert_followed_drives_the_replanning_solvers_episode() {
    // A trainee that always does what the DAgger expert says drives exactly the re-planning
    // solver's episode: the expert keeps its plan while followed (retirements included).
    use marvin::env::graph::EnvGraph;
    let ds = marvin::dataset::read(dataset_dir()).unwrap();
    let graphs: Vec<EnvGraph> = ds.train.iter().map(EnvGraph::from_record).collect();
    let slots = replan_slots(&graphs);
    let (costs, _, retired) = follow_experts(&slots, marvin::env::HOME_FEATURES, |_| {});
    assert!(retired > 0, "no retirement was exercised");
    same_as_replanning(&slots, &costs);
}

#[test]
fn dagger_with_plan_inputs_labels_the_plan_the_network_is_shown() {
    // With the `plan` inputs the re-planner's labels come from the plan the network reads (one
    // solver, not two): every label is the segment "plan_next" marks, a retirement where it
    // marks none, and a trainee that follows them drives the re-planning solver's episode.
    use marvin::env::graph::EnvGraph;
    use marvin::env::{PLAN_FEATURES, PLAN_NEXT};
    use marvin::train::rollout::RETIRE;
    let ds = marvin::dataset::read(dataset_dir()).unwrap();
    let graphs: Vec<EnvGraph> = ds.train.iter().map(EnvGraph::from_record).collect();
    let slots = replan_slots(&graphs);
    let (costs, decisions, retired) = follow_experts(&slots, PLAN_FEATURES, |a| {
        let marked: Vec<usize> = (0..a.obs.len() / PLAN_FEATURES)
            .filter(|&v| a.obs[v * PLAN_FEATURES + PLAN_NEXT] == 1.0)
            .collect();
        match a.target {
            Some(RETIRE) => assert!(marked.is_empty(), "retired past the plan {marked:?}"),
            t => assert_eq!(t.into_iter().collect::<Vec<_>>(), marked),
        }
    });
    assert!(
        retired > 0 && decisions > retired,
        "{decisions} decisions, {retired} retired"
    );
    same_as_replanning(&slots, &costs);
}

#[test]
fn dagger_rollout_expert_followed_drives_the_rollout_planners_episode() {
    // The rollout expert plans every decision afresh from the public state: a trainee that
    // always does what it says drives exactly the rollout planner's own episode. Under
    // fleet-hours, where the network may retire wherever the planner may, so that every
    // decision has a label.
    use marvin::env::graph::EnvGraph;
    use marvin::policy::{Rollout, RolloutOptions};
    use marvin::train::rollout::Teacher;
    let ds = marvin::dataset::read(dataset_dir()).unwrap();
    let graphs: Vec<EnvGraph> = ds.train.iter().take(3).map(EnvGraph::from_record).collect();
    let opts = RolloutOptions::from_method("rollout:w=2:it=10")
        .unwrap()
        .unwrap();
    let slots = expert_slots(&graphs, |i| Teacher::Rollout {
        opts: opts.clone(),
        seed: 60 + i as u64,
    });
    let (costs, decisions, _) = follow_experts(&slots, marvin::env::HOME_FEATURES, |_| {});
    assert!(decisions > 10, "{decisions} decisions");
    for (i, (slot, cost)) in slots.iter().zip(costs).enumerate() {
        let own = own_episode(
            slot,
            &mut Rollout::new("rollout", opts.clone(), 60 + i as u64),
        );
        assert_eq!(cost, own, "graph {i}");
    }
}

#[test]
fn an_expert_is_named_only_for_dagger_and_must_be_one() {
    let run = tempfile::tempdir().unwrap();
    let mut cfg = config(Mode::Dagger, run.path().join("a"), 1);
    cfg.expert = marvin::policy::Method::Oracle;
    let e = train::train(
        &cfg,
        train::Launch::Start,
        &ProgressBar::hidden(),
        &marvin::viz::Plotters,
    )
    .expect_err("the oracle knows the hidden state")
    .to_string();
    assert!(
        e.contains("--expert oracle") && e.contains("rollout"),
        "{e}"
    );
    let mut rl = config(Mode::Rl, run.path().join("b"), 1);
    rl.expert = "rollout".parse().expect("a method");
    let e = train::train(
        &rl,
        train::Launch::Start,
        &ProgressBar::hidden(),
        &marvin::viz::Plotters,
    )
    .expect_err("RL has no expert")
    .to_string();
    assert!(e.contains("only --mode dagger"), "{e}");
    assert!(!run.path().join("a").exists() && !run.path().join("b").exists());
}

#[test]
fn dagger_lowers_the_loss_on_the_experts_labels() {
    let run = tempfile::tempdir().unwrap();
    let mut cfg = config(Mode::Dagger, run.path().to_path_buf(), 24);
    cfg.model.retire = true;
    // Under fleet-hours, where the expert also teaches retirements. (Under the paper's
    // protocol the loss on the balanced expert's labels does not fall in these 24 epochs, 1.62
    // -> 1.64 nats: each re-plan splits the remaining work between the vehicles afresh.)
    cfg.objective = marvin::objective::Objective::FleetHours;
    let s = train::train(
        &cfg,
        train::Launch::Start,
        &ProgressBar::hidden(),
        &marvin::viz::Plotters,
    )
    .expect("trains");
    let first: f64 = s.metrics[..4].iter().map(|m| m.per_decision).sum::<f64>() / 4.0;
    let last: f64 = s.metrics[20..].iter().map(|m| m.per_decision).sum::<f64>() / 4.0;
    assert!(last < first * 0.9, "loss per decision {first} -> {last}");
    assert!(s.metrics.iter().all(|m| m.train_cost_h > 0.0));
}

/// A run folder is never replaced unasked: `--resume` without a checkpoint (which would start
/// from scratch over the run), a new run into an existing folder, and `--resume` with another
/// dataset are each refused, and the folder is left as it was.
#[test]
fn run_folders_are_never_replaced_unasked() {
    let run = tempfile::tempdir().unwrap();
    let cfg = config(Mode::Il, run.path().to_path_buf(), 4);
    train::train(
        &cfg,
        train::Launch::Start,
        &ProgressBar::hidden(),
        &marvin::viz::Plotters,
    )
    .expect("trains");
    let metrics = || std::fs::read_to_string(run.path().join("metrics.csv")).unwrap();
    let before = metrics();
    let err = |launch, cfg: &TrainConfig| {
        train::train(cfg, launch, &ProgressBar::hidden(), &marvin::viz::Plotters)
            .expect_err("refused")
            .to_string()
    };
    let e = err(train::Launch::Start, &cfg);
    assert!(
        e.contains("already holds a training run") && e.contains("--overwrite"),
        "{e}"
    );
    assert_eq!(metrics(), before, "a refused start touched the run");

    std::fs::remove_file(run.path().join("checkpoint.safetensors")).unwrap();
    let e = err(train::Launch::Resume, &cfg);
    assert!(e.contains("no checkpoint.safetensors"), "{e}");
    assert_eq!(metrics(), before, "a refused resume touched the run");

    // --resume with another dataset (same sizes, other graphs) is refused by its identity.
    let run2 = tempfile::tempdir().unwrap();
    let cfg2 = config(Mode::Il, run2.path().to_path_buf(), 2);
    train::train(
        &cfg2,
        train::Launch::Start,
        &ProgressBar::hidden(),
        &marvin::viz::Plotters,
    )
    .expect("trains");
    let other = tempfile::tempdir().unwrap();
    copy_regenerated(other.path(), 9);
    let moved = TrainConfig {
        dataset: other.path().to_path_buf(),
        epochs: 4,
        ..cfg2.clone()
    };
    let e = err(train::Launch::Resume, &moved);
    assert!(e.contains("another dataset"), "{e}");

    // --overwrite starts over, as asked.
    let s = train::train(
        &cfg,
        train::Launch::Overwrite,
        &ProgressBar::hidden(),
        &marvin::viz::Plotters,
    )
    .expect("trains");
    assert_eq!(s.epochs, 4);
    assert_eq!(metrics().lines().count(), 5);
}

/// The tiny dataset drawn with another seed, written to `out`.
fn copy_regenerated(out: &Path, seed: u64) {
    let nets = tempfile::tempdir().unwrap();
    common::tiny_dataset_seeded(nets.path(), out, seed);
}

/// The imitation cache is keyed on the dataset's identity (keyed on graph ids alone, it would
/// serve the tours of other graphs after a regeneration in place): an old cache put back beside
/// a regenerated dataset is solved again.
#[test]
fn a_stale_imitation_cache_is_not_reused() {
    let data = tempfile::tempdir().unwrap();
    copy_regenerated(data.path(), 21);
    let run = tempfile::tempdir().unwrap();
    let cfg = TrainConfig {
        dataset: data.path().to_path_buf(),
        ..config(Mode::Il, run.path().to_path_buf(), 1)
    };
    train::train(
        &cfg,
        train::Launch::Start,
        &ProgressBar::hidden(),
        &marvin::viz::Plotters,
    )
    .expect("trains");
    let cache = train::cache::cache_path(data.path(), cfg.seed, cfg.objective);
    let old_cache = std::fs::read(&cache).expect("the cache was written");
    // Regenerate in place with another seed (same sizes, so the same graph ids), then put the
    // old cache back.
    copy_regenerated(data.path(), 22);
    assert!(!cache.exists(), "the regeneration kept the old cache");
    std::fs::write(&cache, &old_cache).unwrap();
    let ds = marvin::dataset::read(data.path()).unwrap();
    let key = train::cache::CacheKey {
        version: train::cache::CACHE_VERSION,
        seed: cfg.seed,
        agents: cfg.agents,
        passes: cfg.passes.clone(),
        traffic: cfg.traffic,
        objective: cfg.objective,
        dataset: marvin::dataset::identity(data.path()).unwrap(),
        solver: marvin::solver::SEARCH_VERSION,
    };
    let solved =
        train::cache::load_or_build(data.path(), &ds.train, 4, key, &ProgressBar::hidden())
            .unwrap();
    for (s, g) in solved.iter().zip(&ds.train) {
        assert_eq!(s.graph_id, g.id);
        assert_eq!(s.passes.len(), g.len(), "tours of another graph");
    }
    assert_ne!(
        std::fs::read(&cache).unwrap(),
        old_cache,
        "the stale cache was kept"
    );
}

/// A bit-flipped checkpoint is refused by its checksum instead of resuming with different
/// weights.
#[test]
fn a_damaged_checkpoint_is_not_resumed() {
    let run = tempfile::tempdir().unwrap();
    let cfg = config(Mode::Il, run.path().to_path_buf(), 2);
    train::train(
        &cfg,
        train::Launch::Start,
        &ProgressBar::hidden(),
        &marvin::viz::Plotters,
    )
    .expect("trains");
    let ckpt = run.path().join("checkpoint.safetensors");
    let mut bytes = std::fs::read(&ckpt).unwrap();
    let last = bytes.len() - 5;
    bytes[last] ^= 0x01;
    std::fs::write(&ckpt, bytes).unwrap();
    let more = TrainConfig { epochs: 4, ..cfg };
    let e = train::train(
        &more,
        train::Launch::Resume,
        &ProgressBar::hidden(),
        &marvin::viz::Plotters,
    )
    .expect_err("refused")
    .to_string();
    assert!(
        e.contains("checkpoint.safetensors") && e.contains("checksum"),
        "{e}"
    );
}

/// A learning rate that blows the weights up stops the run with an error that names the epoch
/// and the learning rate, instead of training on with NaN weights (which still pick moves,
/// every logit tied, and once came out of a sweep as its best cell).
#[test]
fn a_diverging_run_stops_with_an_error() {
    let run = tempfile::tempdir().unwrap();
    let cfg = TrainConfig {
        lr: 3.0,
        clip: 0.0,
        ..config(Mode::Il, run.path().to_path_buf(), 20)
    };
    let e = train::train(
        &cfg,
        train::Launch::Start,
        &ProgressBar::hidden(),
        &marvin::viz::Plotters,
    )
    .expect_err("diverges")
    .to_string();
    assert!(
        e.contains("training diverged") && e.contains("--lr 3e0") && e.contains("epoch "),
        "{e}"
    );
}

/// Each validation point is in metrics.csv as soon as it is measured, between checkpoints too
/// (what a sweep's early stopping reads while the run goes on): a `marvin train` that
/// validates every epoch and checkpoints only at its end shows its points while it runs.
#[test]
fn validation_points_are_written_when_measured() {
    let run = tempfile::tempdir().unwrap();
    let out = run.path().join("run");
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_marvin"))
        .args(["train", "--mode", "il", "--dataset"])
        .arg(dataset_dir())
        .arg("--out")
        .arg(&out)
        .args(["--epochs", "100000", "--batch", "2", "--val-every", "1"])
        .args(["--val-episodes", "2", "--checkpoint-every", "100000"])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .expect("marvin train starts");
    let t0 = std::time::Instant::now();
    let rows = loop {
        let csv = std::fs::read_to_string(out.join("metrics.csv")).unwrap_or_default();
        let validated = csv
            .lines()
            .skip(1)
            .filter(|l| l.split(',').nth(6).is_some_and(|v| !v.is_empty()))
            .count();
        if validated >= 2 || t0.elapsed().as_secs() > 120 {
            break validated;
        }
        assert!(
            child.try_wait().expect("wait").is_none(),
            "train ended early"
        );
        std::thread::sleep(std::time::Duration::from_millis(20));
    };
    let _ = child.kill();
    let _ = child.wait();
    assert!(rows >= 2, "{rows} validation points on disk after 120 s");
}

/// Wider channels: `--hidden 32` with `--init` from 16-wide weights starts the run
/// as their function (the widening of `Marvin::widened`); a narrower width is refused.
#[test]
fn a_narrow_network_fine_tunes_into_a_wider_one() {
    let dir = tempfile::tempdir().unwrap();
    let (narrow, init) = saved_net(
        dir.path(),
        "narrow",
        model::ModelConfig {
            seed: 5,
            ..model::ModelConfig::default()
        },
    );
    let mut cfg = config(Mode::Il, dir.path().join("wide"), 1);
    cfg.init = Some(init.clone());
    cfg.model.hidden = 32;
    let wide = train::initial_network(&cfg).expect("the network a run starts from");
    model::save(&wide, &dir.path().join("wide.safetensors"), &[]).unwrap();
    assert_eq!(wide.config.hidden, 32);
    // Same decisions as the narrow network on an episode of the dataset.
    let drive = |m: &Marvin| greedy_routes(m, None, 4);
    assert_eq!(drive(&narrow), drive(&wide));
    let mut back = config(Mode::Il, dir.path().join("narrow-again"), 1);
    back.init = Some(dir.path().join("wide.safetensors"));
    let e = train::train(
        &back,
        train::Launch::Start,
        &ProgressBar::hidden(),
        &marvin::viz::Plotters,
    )
    .expect_err("a wide network cannot be narrowed");
    assert!(e.to_string().contains("wider than --hidden"), "{e}");
}

/// A training checkpoint reads as the network it holds (what `marvin eval --weights` and
/// `--init` do with one), its Adam moments skipped: the same parameters as the run's last
/// network at that epoch.
#[test]
fn a_checkpoint_reads_as_its_network() {
    let run = tempfile::tempdir().unwrap();
    train::train(
        &config(Mode::Rl, run.path().to_path_buf(), 2),
        train::Launch::Start,
        &ProgressBar::hidden(),
        &marvin::viz::Plotters,
    )
    .unwrap();
    let (last, _) = model::load(&run.path().join("last.safetensors")).unwrap();
    let (ckpt, meta) = model::load(&run.path().join("checkpoint.safetensors")).unwrap();
    assert_eq!(meta.get("epoch").map(String::as_str), Some("2"));
    assert_eq!(params(&last), params(&ckpt));
}

/// Training at another K: `--iterations` with `--init` from weights trained at K = 5
/// starts from the file's function run at the requested K, trains and saves a network that
/// runs that K, and a K out of range is refused with the bound.
#[test]
fn an_init_file_trains_at_the_requested_iterations() {
    let dir = tempfile::tempdir().unwrap();
    let (five, init) = saved_net(
        dir.path(),
        "k5",
        model::ModelConfig {
            seed: 6,
            ..model::ModelConfig::default()
        },
    );
    assert_eq!(five.config.iterations, 5);
    let mut cfg = config(Mode::Il, dir.path().join("k10"), 1);
    cfg.init = Some(init.clone());
    cfg.model.iterations = 10;
    let ten = train::initial_network(&cfg).expect("the network a run starts from");
    assert_eq!(ten.config.iterations, 10);
    train::train(
        &cfg,
        train::Launch::Start,
        &ProgressBar::hidden(),
        &marvin::viz::Plotters,
    )
    .expect("one epoch");
    let (trained, _) = model::load(&dir.path().join("k10/last.safetensors")).unwrap();
    assert_eq!(trained.config.iterations, 10);
    // The same function as the file run at K = 10: same decisions on an episode.
    assert_eq!(
        greedy_routes(&five, Some(10), 4),
        greedy_routes(&ten, None, 4)
    );
    let mut huge = config(Mode::Il, dir.path().join("huge"), 1);
    huge.init = Some(init);
    huge.model.iterations = 1_000_000;
    let e = train::train(
        &huge,
        train::Launch::Start,
        &ProgressBar::hidden(),
        &marvin::viz::Plotters,
    )
    .expect_err("a K beyond the bound is refused");
    assert!(e.to_string().contains("from 1 to 100"), "{e}");
}

/// Entropy regularisation: with a dominant entropy weight, RL flattens the policy
/// (the spread of its logits over the open segments shrinks), and without it, it does not.
#[test]
fn the_entropy_bonus_flattens_the_policy() {
    let (g, setup) = val_episode(9);
    // Standard deviation of the first decision's logits over the segments it may choose.
    let spread = |m: &Marvin| -> f64 {
        let mut p = model::MarvinPolicy::new(m.clone(), model::PolicyOptions::default());
        let env = marvin::env::Env::new(&g, setup.clone()).unwrap();
        marvin::policy::Policy::reset(&mut p, &env).unwrap();
        let (logits, _) = p.scores(&env, 0).unwrap();
        let open: Vec<f64> = logits
            .iter()
            .filter(|&&l| l > -1e8)
            .map(|&l| f64::from(l))
            .collect();
        let mean = open.iter().sum::<f64>() / open.len() as f64;
        (open.iter().map(|l| (l - mean).powi(2)).sum::<f64>() / open.len() as f64).sqrt()
    };
    let trained = |entropy: f64, name: &str| {
        let dir = tempfile::tempdir().unwrap();
        let cfg = TrainConfig {
            entropy,
            ..config(Mode::Rl, dir.path().join(name), 8)
        };
        train::train(
            &cfg,
            train::Launch::Start,
            &ProgressBar::hidden(),
            &marvin::viz::Plotters,
        )
        .expect("trains");
        model::load(&dir.path().join(name).join("last.safetensors"))
            .unwrap()
            .0
    };
    let start = Marvin::new(
        TrainConfig::default().model,
        candle_core::DType::F32,
        &candle_core::Device::Cpu,
    )
    .unwrap();
    let (s0, plain, flat) = (
        spread(&start),
        spread(&trained(0.0, "plain")),
        spread(&trained(100.0, "flat")),
    );
    assert!(flat < 0.5 * s0, "spread {s0} -> {flat} with the bonus");
    assert!(
        flat < 0.5 * plain,
        "spread {plain} without the bonus, {flat} with it"
    );
}

#[test]
fn a_fleet_mix_trains_other_fleet_sizes_and_is_refused_where_it_cannot_apply() {
    let plain_dir = tempfile::tempdir().unwrap();
    let mixed_dir = tempfile::tempdir().unwrap();
    let plain = config(Mode::Rl, plain_dir.path().to_path_buf(), 3);
    let mixed = TrainConfig {
        fleet_mix: vec![1, 3],
        ..config(Mode::Rl, mixed_dir.path().to_path_buf(), 3)
    };
    for cfg in [&plain, &mixed] {
        train::train(
            cfg,
            train::Launch::Start,
            &ProgressBar::hidden(),
            &marvin::viz::Plotters,
        )
        .expect("trains");
    }
    let weights = |d: &Path| params(&model::load(&d.join("last.safetensors")).unwrap().0);
    // The same seed and graphs, other fleets: other episodes, so other gradients.
    assert_ne!(weights(plain_dir.path()), weights(mixed_dir.path()));

    // A folder that lives to the end of the test: the refused RL run has written train.json.
    let refused = tempfile::tempdir().unwrap();
    let il = TrainConfig {
        fleet_mix: vec![1, 2],
        ..config(Mode::Il, refused.path().join("il"), 1)
    };
    let e = train::train(
        &il,
        train::Launch::Start,
        &ProgressBar::hidden(),
        &marvin::viz::Plotters,
    )
    .unwrap_err();
    assert!(e.to_string().contains("--fleet-mix"), "{e}");
    let huge = TrainConfig {
        fleet_mix: vec![2, 1000],
        ..config(Mode::Rl, refused.path().join("rl"), 1)
    };
    let e = train::train(
        &huge,
        train::Launch::Start,
        &ProgressBar::hidden(),
        &marvin::viz::Plotters,
    )
    .unwrap_err();
    assert!(e.to_string().contains("1000 agents cannot start"), "{e}");
}

#[test]
fn each_fleet_of_a_mix_trains_on_its_own_dataset() {
    let nets = tempfile::tempdir().unwrap();
    let other = tempfile::tempdir().unwrap();
    common::tiny_dataset_seeded(nets.path(), other.path(), 11);
    let runs = tempfile::tempdir().unwrap();
    let mixed = |name: &str, sets: Vec<PathBuf>| TrainConfig {
        fleet_mix: vec![1, 3],
        mix_datasets: sets,
        ..config(Mode::Rl, runs.path().join(name), 3)
    };
    let plain = mixed("plain", Vec::new());
    // Naming the run's own dataset for every size is the plain mix, step for step.
    let same = mixed("same", vec![dataset_dir().into(), dataset_dir().into()]);
    // Three vehicles on the other graphs: other episodes, other gradients.
    let split = mixed("split", vec![dataset_dir().into(), other.path().into()]);
    for cfg in [&plain, &same, &split] {
        train::train(
            cfg,
            train::Launch::Start,
            &ProgressBar::hidden(),
            &marvin::viz::Plotters,
        )
        .expect("trains");
    }
    let weights =
        |c: &TrainConfig| params(&model::load(&c.out.join("last.safetensors")).unwrap().0);
    assert_eq!(weights(&plain), weights(&same));
    assert_ne!(weights(&plain), weights(&split));
    assert!(runs.path().join("split/train.json").exists());

    let short = mixed("short", vec![other.path().into()]);
    let e = train::train(
        &short,
        train::Launch::Start,
        &ProgressBar::hidden(),
        &marvin::viz::Plotters,
    )
    .unwrap_err();
    assert!(e.to_string().contains("one per size"), "{e}");
}

#[test]
fn kept_validation_networks_are_the_ones_validated() {
    let run = tempfile::tempdir().unwrap();
    let cfg = TrainConfig {
        val_every: 2,
        keep_validated: true,
        ..config(Mode::Il, run.path().to_path_buf(), 4)
    };
    train::train(
        &cfg,
        train::Launch::Start,
        &ProgressBar::hidden(),
        &marvin::viz::Plotters,
    )
    .expect("trains");
    let kept = run.path().join(train::VALIDATED_DIR);
    let mut names: Vec<String> = std::fs::read_dir(&kept)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    assert_eq!(
        names,
        ["epoch-00002.safetensors", "epoch-00004.safetensors"]
    );
    // The last one is the network the run ended with, and it records its validation cost.
    let (last, _) = model::load(&run.path().join("last.safetensors")).unwrap();
    let (kept4, meta) = model::load(&kept.join("epoch-00004.safetensors")).unwrap();
    assert_eq!(params(&last), params(&kept4));
    assert!(meta.contains_key("val_cost_h"), "{meta:?}");
    // Starting over deletes them with the rest of the run.
    let again = TrainConfig {
        keep_validated: false,
        ..cfg
    };
    train::train(
        &again,
        train::Launch::Overwrite,
        &ProgressBar::hidden(),
        &marvin::viz::Plotters,
    )
    .expect("trains");
    assert!(!kept.exists());
}

#[test]
fn micro_batches_add_up_to_the_batchs_step() {
    let whole_dir = tempfile::tempdir().unwrap();
    let micro_dir = tempfile::tempdir().unwrap();
    let whole = config(Mode::Il, whole_dir.path().to_path_buf(), 2);
    let micro = TrainConfig {
        micro_batch: Some(2),
        ..config(Mode::Il, micro_dir.path().to_path_buf(), 2)
    };
    let a = train::train(
        &whole,
        train::Launch::Start,
        &ProgressBar::hidden(),
        &marvin::viz::Plotters,
    )
    .expect("trains");
    let b = train::train(
        &micro,
        train::Launch::Start,
        &ProgressBar::hidden(),
        &marvin::viz::Plotters,
    )
    .expect("trains");
    // Imitation is teacher-forced, so three micro-batches of 2 see what one batch of 6 sees:
    // the same loss and the same gradient (its norm is logged before clipping, so a share
    // divided by the wrong batch size shows here even though Adam's step would hide it).
    for (x, y) in a.metrics.iter().zip(&b.metrics) {
        assert!(
            (x.loss - y.loss).abs() <= 1e-5 * x.loss.abs(),
            "{x:?} / {y:?}"
        );
        assert!(
            (x.grad_norm - y.grad_norm).abs() <= 1e-4 * x.grad_norm,
            "{x:?} / {y:?}"
        );
    }
    let weights = |d: &Path| params(&model::load(&d.join("last.safetensors")).unwrap().0);
    let (wa, wb) = (weights(whole_dir.path()), weights(micro_dir.path()));
    // Summation order differs, and Adam's first steps are nearly signs, so a gradient within
    // rounding of zero may step the other way; every other parameter lands in the same place.
    let same = wa
        .iter()
        .zip(&wb)
        .filter(|(x, y)| (*x - *y).abs() < 1e-5)
        .count();
    assert!(same * 1000 >= wa.len() * 999, "{same} of {}", wa.len());
    // A run may resume with another micro-batch (the machine it resumes on may have less
    // memory) and start keeping its validated networks.
    let resumed = TrainConfig {
        epochs: 3,
        micro_batch: Some(3),
        keep_validated: true,
        ..whole.clone()
    };
    let s = train::train(
        &resumed,
        train::Launch::Resume,
        &ProgressBar::hidden(),
        &marvin::viz::Plotters,
    )
    .expect("resumes");
    assert_eq!(s.epochs, 3);

    // RL with sampled baselines: an instance's five rollouts share a micro-batch.
    let rl_dir = tempfile::tempdir().unwrap();
    let rl = TrainConfig {
        baseline: train::Baseline::Samples,
        micro_batch: Some(5),
        ..config(Mode::Rl, rl_dir.path().to_path_buf(), 2)
    };
    let s = train::train(
        &rl,
        train::Launch::Start,
        &ProgressBar::hidden(),
        &marvin::viz::Plotters,
    )
    .expect("trains");
    assert!(s
        .metrics
        .iter()
        .all(|m| m.grad_norm.is_finite() && m.grad_norm > 0.0));
    let split = TrainConfig {
        micro_batch: Some(3),
        ..rl.clone()
    };
    let e = train::train(
        &split,
        train::Launch::Overwrite,
        &ProgressBar::hidden(),
        &marvin::viz::Plotters,
    )
    .unwrap_err();
    assert!(e.to_string().contains("multiple of 5"), "{e}");
}

/// `marvin train` with `args` (after `--mode il`, `dataset`, `--out out` and, unless `args`
/// say otherwise, a run of one epoch of two graphs without validation), waited for at most
/// `limit` seconds: a hung run fails the test instead of hanging it.
fn marvin_train(dataset: &Path, out: &Path, args: &[&str], limit: u64) -> std::process::Output {
    let short = [("--epochs", "1"), ("--batch", "2"), ("--val-episodes", "0")]
        .into_iter()
        .filter(|(k, _)| !args.contains(k))
        .flat_map(|(k, v)| [k, v]);
    let child = std::process::Command::new(env!("CARGO_BIN_EXE_marvin"))
        .args(["train", "--mode", "il", "--dataset"])
        .arg(dataset)
        .arg("--out")
        .arg(out)
        .args(short)
        .args(args)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("marvin train starts");
    let pid = child.id();
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let _ = tx.send(child.wait_with_output());
    });
    match rx.recv_timeout(std::time::Duration::from_secs(limit)) {
        Ok(out) => out.expect("marvin train runs"),
        Err(_) => {
            // SAFETY: signalling the child this test started, by its id.
            unsafe { libc::kill(pid as i32, libc::SIGKILL) };
            panic!("marvin train {args:?} still running after {limit} s");
        }
    }
}

/// A copy of the tiny dataset's files (without its IL caches) in a folder of its own, so that
/// a test can damage its cache without disturbing the others.
fn own_dataset() -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    for e in std::fs::read_dir(dataset_dir()).unwrap() {
        let p = e.unwrap().path();
        let name = p.file_name().unwrap().to_string_lossy().into_owned();
        if p.is_file() && !name.starts_with("il-cache") {
            std::fs::copy(&p, dir.path().join(&name)).unwrap();
        }
    }
    dir
}

/// Nonsense learning settings (a negative, zero or non-finite learning rate, a decay outside
/// (0, 1], a negative or NaN clip, zero intervals and sizes) are refused in one line that names
/// the option and its range, before the run folder exists; and a refused --overwrite leaves the
/// run it would have replaced.
#[test]
fn nonsense_learning_settings_are_refused_before_anything_is_written() {
    let dir = tempfile::tempdir().unwrap();
    let cases: &[(&[&str], &str)] = &[
        (
            &["--lr=-0.01"],
            "--lr -0.01: must be a finite number above 0",
        ),
        (&["--lr", "0"], "--lr 0: must be a finite number above 0"),
        (
            &["--lr", "nan"],
            "--lr NaN: must be a finite number above 0",
        ),
        (
            &["--lr", "inf"],
            "--lr inf: must be a finite number above 0",
        ),
        (
            &["--lr-decay=-5"],
            "--lr-decay -5: must be above 0 and at most 1",
        ),
        (
            &["--lr-decay", "2"],
            "--lr-decay 2: must be above 0 and at most 1",
        ),
        (
            &["--clip=-1"],
            "--clip -1: must be a finite number of at least 0",
        ),
        (
            &["--clip", "nan"],
            "--clip NaN: must be a finite number of at least 0",
        ),
        (
            &["--lr-decay-every", "0"],
            "--lr-decay-every 0: must be at least 1",
        ),
        (
            &["--checkpoint-every", "0"],
            "--checkpoint-every 0: must be at least 1",
        ),
        (&["--val-every", "0"], "--val-every 0: must be at least 1"),
        (&["--epochs", "0"], "--epochs 0: must be at least 1"),
        (&["--batch", "0"], "--batch 0: must be at least 1"),
        (&["--agents", "0"], "--agents 0: must be at least 1"),
        (
            &["--train-graphs", "0"],
            "--train-graphs 0: must be at least 1",
        ),
        (
            &["--entropy=-1"],
            "--entropy -1: must be a finite number of at least 0",
        ),
        (
            &["--hidden", "20"],
            "--hidden 20: must be one of 16, 32, 64",
        ),
        (
            &["--iterations", "0"],
            "--iterations 0: must be from 1 to 100",
        ),
    ];
    for (i, (args, want)) in cases.iter().enumerate() {
        let out = dir.path().join(format!("run-{i}"));
        let o = marvin_train(dataset_dir(), &out, args, 120);
        let e = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{args:?} was accepted: {e}");
        assert_eq!(e.trim().lines().count(), 1, "{args:?}: one line: {e}");
        assert!(e.contains(want), "{args:?}: {e}");
        assert!(!out.exists(), "{args:?}: the run folder was created");
    }
    // The library refuses them too, for callers without the command line.
    let cfg = TrainConfig {
        lr: -0.01,
        ..config(Mode::Il, dir.path().join("lib"), 1)
    };
    let e = train::train(
        &cfg,
        train::Launch::Start,
        &ProgressBar::hidden(),
        &marvin::viz::Plotters,
    )
    .unwrap_err();
    assert!(e.to_string().contains("--lr -0.01"), "{e}");
    assert!(!dir.path().join("lib").exists());

    let run = dir.path().join("kept");
    let o = marvin_train(dataset_dir(), &run, &[], 300);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let before = std::fs::read(run.join("checkpoint.safetensors")).unwrap();
    let o = marvin_train(dataset_dir(), &run, &["--overwrite", "--clip", "nan"], 120);
    assert!(!o.status.success());
    assert_eq!(
        std::fs::read(run.join("checkpoint.safetensors")).unwrap(),
        before,
        "a refused --overwrite deleted the run"
    );
    // Nor does an --init file that cannot be read.
    let bad = dir.path().join("bad.safetensors");
    std::fs::write(&bad, b"not weights").unwrap();
    let o = marvin_train(
        dataset_dir(),
        &run,
        &["--overwrite", "--init", bad.to_str().unwrap()],
        120,
    );
    assert!(!o.status.success());
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("bad.safetensors"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert_eq!(
        std::fs::read(run.join("checkpoint.safetensors")).unwrap(),
        before,
        "a bad --init cost --overwrite the run"
    );
}

/// A flipped byte in the IL cache is caught by its checksum: the next run says so, naming the
/// file, and solves the instances again (the same tours, so the same file), never training on
/// altered ones. A cache whose checksum holds but whose tours name a segment outside their
/// graph is refused by name, at once, instead of panicking in an episode thread and hanging.
#[test]
fn a_damaged_imitation_cache_is_never_trained_on() {
    let data = own_dataset();
    let runs = tempfile::tempdir().unwrap();
    let o = marvin_train(data.path(), &runs.path().join("a"), &[], 300);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let cache = train::cache::cache_path(data.path(), 0, Objective::Paper);
    let good = std::fs::read(&cache).expect("the cache was written");

    let mut flipped = good.clone();
    let mid = flipped.len() / 2;
    flipped[mid] ^= 0x10;
    std::fs::write(&cache, &flipped).unwrap();
    let o = marvin_train(data.path(), &runs.path().join("b"), &[], 300);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{e}");
    assert!(
        e.contains(&cache.display().to_string()) && e.contains("checksum"),
        "the damage is reported: {e}"
    );
    assert_eq!(std::fs::read(&cache).unwrap(), good, "solved again");

    let (key, mut solved) = train::cache::read(&cache).unwrap().expect("a cache");
    let tour = solved[0]
        .tours
        .iter_mut()
        .find(|t| !t.is_empty())
        .expect("a tour");
    tour[0] = 999;
    train::cache::write(&cache, &key, &solved).unwrap();
    let o = marvin_train(data.path(), &runs.path().join("c"), &[], 120);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "trained on a foreign cache: {e}");
    assert!(!e.contains("panicked"), "{e}");
    assert!(
        e.contains(&cache.display().to_string())
            && e.contains("instance 0: segment 999 is outside"),
        "{e}"
    );
}

/// A checkpoint used as weights reports the run's own provenance: `weights info` and `eval
/// --weights` read the objective and mode of its training configuration (they took it for a
/// fleet-hours network), also from a checkpoint written before checkpoints carried the keys.
#[test]
fn a_checkpoint_used_as_weights_says_how_it_was_trained() {
    let run = tempfile::tempdir().unwrap();
    let cfg = TrainConfig {
        objective: Objective::Makespan,
        ..config(Mode::Il, run.path().to_path_buf(), 2)
    };
    train::train(
        &cfg,
        train::Launch::Start,
        &ProgressBar::hidden(),
        &marvin::viz::Plotters,
    )
    .expect("trains");
    let ckpt = run.path().join("checkpoint.safetensors");
    let marvin = |args: &[&std::ffi::OsStr]| {
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_marvin"))
            .args(args)
            .output()
            .expect("marvin runs");
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        o
    };
    let info = |file: &Path| -> serde_json::Value {
        let o = marvin(&[
            "weights".as_ref(),
            "info".as_ref(),
            file.as_os_str(),
            "--json".as_ref(),
        ]);
        serde_json::from_slice(&o.stdout).expect("json")
    };
    let meta = &info(&ckpt)["metadata"];
    assert_eq!(meta["objective"], "makespan", "{meta}");
    assert_eq!(meta["mode"], "il", "{meta}");
    assert_eq!(meta["epoch"], "2", "{meta}");
    let o = marvin(&[
        "eval".as_ref(),
        "--dataset".as_ref(),
        dataset_dir().as_os_str(),
        "--split".as_ref(),
        "val".as_ref(),
        "--episodes".as_ref(),
        "1".as_ref(),
        "--methods".as_ref(),
        "marvin".as_ref(),
        "--weights".as_ref(),
        ckpt.as_os_str(),
        "--objective".as_ref(),
        "paper".as_ref(),
    ]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        e.contains("trained for the makespan objective") && !e.contains("fleet-hours"),
        "{e}"
    );

    // The same checkpoint without the provenance keys, as checkpoints were written before.
    let bytes = std::fs::read(&ckpt).unwrap();
    let (_, header) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let mut old_meta = header.metadata().clone().expect("metadata");
    for k in ["mode", "objective", "seed", "batch", "agents"] {
        old_meta.remove(k);
    }
    let tensors: Vec<(String, candle_core::Tensor)> =
        candle_core::safetensors::load_buffer(&bytes, &candle_core::Device::Cpu)
            .unwrap()
            .into_iter()
            .collect();
    let old = run.path().join("old-checkpoint.safetensors");
    std::fs::write(&old, model::weights::to_bytes(tensors, old_meta).unwrap()).unwrap();
    let meta = &info(&old)["metadata"];
    assert_eq!(meta["objective"], "makespan", "{meta}");
    assert_eq!(meta["mode"], "il", "{meta}");
}

/// A resumed run with other settings is refused naming each setting that differs, with its
/// value then and now, not the whole stored configuration.
#[test]
fn a_resume_with_other_settings_names_what_differs() {
    let run = tempfile::tempdir().unwrap();
    let cfg = config(Mode::Il, run.path().to_path_buf(), 2);
    train::train(
        &cfg,
        train::Launch::Start,
        &ProgressBar::hidden(),
        &marvin::viz::Plotters,
    )
    .expect("trains");
    let mut other = TrainConfig {
        epochs: 4,
        lr: 1e-3,
        seed: 3,
        ..cfg.clone()
    };
    other.model.hidden = 32;
    other.model.seed = 3;
    let e = train::train(
        &other,
        train::Launch::Resume,
        &ProgressBar::hidden(),
        &marvin::viz::Plotters,
    )
    .expect_err("refused")
    .to_string();
    assert!(
        e.contains("--lr: was 0.003, now 0.001")
            && e.contains("--hidden: was 16, now 32")
            && e.contains("--seed: was 0, now 3"),
        "{e}"
    );
    assert_eq!(e.matches("--seed").count(), 1, "{e}");
    assert!(
        !e.contains("uniform:3") && !e.contains("--epochs"),
        "the whole configuration: {e}"
    );
}

/// Divergence caused by the entropy weight names it, not the learning rate.
#[test]
fn divergence_from_the_entropy_weight_names_it() {
    let run = tempfile::tempdir().unwrap();
    let cfg = TrainConfig {
        entropy: 1e30,
        ..config(Mode::Rl, run.path().to_path_buf(), 4)
    };
    let e = train::train(
        &cfg,
        train::Launch::Start,
        &ProgressBar::hidden(),
        &marvin::viz::Plotters,
    )
    .expect_err("diverges")
    .to_string();
    assert!(
        e.contains("training diverged") && e.contains("--entropy 1e30") && !e.contains("--lr"),
        "{e}"
    );
}
