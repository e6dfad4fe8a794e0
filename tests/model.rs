//! The MARVIN network: gradients of the custom parts against finite differences (f64), masking,
//! batching with padding, chunked pairwise step, weights round trip, shipped weights.

use candle_core::{DType, Device, Tensor, Var};
use marvin::dataset::Edge;
use marvin::env::graph::EnvGraph;
use marvin::env::{
    Env, EpisodeSetup, Execution, FLEET_FEATURES, HOME_FEATURES, NODE_FEATURES, PLAN_FEATURES,
    ROUTE_FEATURES,
};
use marvin::model::{
    self, choice_bias, Comm, GraphInput, Inputs, Marvin, MarvinPolicy, ModelConfig, PolicyOptions,
    Variant, CHANNELS,
};
use marvin::objective::Objective;
use marvin::policy::{Policy, Replan};
use marvin::traffic::Congestion;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::path::Path;

/// A small strongly connected graph: a ring with chords.
fn ring(n: usize, seed: u64) -> EnvGraph {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let t: Vec<f64> = (0..n).map(|_| rng.random_range(5.0..60.0)).collect();
    let mut edges = Vec::new();
    for i in 0..n {
        for j in [(i + 1) % n, (i + 3) % n] {
            if j != i
                && !edges
                    .iter()
                    .any(|e: &Edge| e.from as usize == i && e.to as usize == j)
            {
                edges.push(Edge {
                    from: i as u32,
                    to: j as u32,
                    weight_s: t[j],
                });
            }
        }
    }
    EnvGraph::from_parts(
        n,
        &edges,
        t,
        vec![100.0; n],
        vec![10.0; n],
        vec![1; n],
        None,
    )
}

fn rand_tensor(shape: &[usize], rng: &mut ChaCha8Rng, dev: &Device) -> Tensor {
    let n: usize = shape.iter().product();
    let v: Vec<f64> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
    Tensor::from_vec(v, shape, dev).expect("tensor")
}

/// Compares d f / d x from autograd with central differences on a few coordinates.
fn check_grad(x: &Var, f: &dyn Fn() -> Tensor, coords: usize, rng: &mut ChaCha8Rng) {
    let y = f();
    let grads = y.backward().expect("backward");
    let g = grads.get(x.as_tensor()).expect("gradient");
    let gv: Vec<f64> = g.flatten_all().unwrap().to_vec1().unwrap();
    let base: Vec<f64> = x.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
    let shape = x.dims().to_vec();
    let h = 1e-6;
    for _ in 0..coords {
        let i = rng.random_range(0..base.len());
        let eval = |d: f64| {
            let mut v = base.clone();
            v[i] += d;
            x.set(&Tensor::from_vec(v, shape.as_slice(), &Device::Cpu).unwrap())
                .unwrap();
            f().to_scalar::<f64>().unwrap()
        };
        let num = (eval(h) - eval(-h)) / (2.0 * h);
        x.set(&Tensor::from_vec(base.clone(), shape.as_slice(), &Device::Cpu).unwrap())
            .unwrap();
        let err = (num - gv[i]).abs() / (1e-6 + num.abs().max(gv[i].abs()));
        assert!(
            err < 1e-4 || (num - gv[i]).abs() < 1e-8,
            "coordinate {i}: autograd {} vs finite difference {num}",
            gv[i]
        );
    }
}

fn model64(comm: Comm) -> Marvin {
    let cfg = ModelConfig {
        comm,
        seed: 3,
        ..ModelConfig::default()
    };
    Marvin::new(cfg, DType::F64, &Device::Cpu).expect("model")
}

#[test]
fn pairwise_fusion_gradients_match_finite_differences() {
    let dev = Device::Cpu;
    let m = model64(Comm::Att);
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let (r, n) = (3, 5);
    let att = Var::from_tensor(&rand_tensor(&[r, n], &mut rng, &dev)).unwrap();
    let s1 = rand_tensor(&[r, n, 16], &mut rng, &dev);
    // Column 4 is forbidden (padding): it must get no weight and no gradient trouble.
    let bias: Vec<f64> = (0..r * n)
        .map(|k| if k % n == 4 { -1e9 } else { 0.0 })
        .collect();
    let bias = Tensor::from_vec(bias, (r, n), &dev).unwrap();
    let w = rand_tensor(&[r, n], &mut rng, &dev);
    let f = || {
        m.fuse(att.as_tensor(), &s1, &bias)
            .unwrap()
            .mul(&w)
            .unwrap()
            .sum_all()
            .unwrap()
    };
    let fused: Vec<Vec<f64>> = m
        .fuse(att.as_tensor(), &s1, &bias)
        .unwrap()
        .to_vec2()
        .unwrap();
    for row in &fused {
        assert!((row.iter().sum::<f64>() - 1.0).abs() < 1e-12);
        assert_eq!(row[4], 0.0);
    }
    check_grad(&att, &f, 10, &mut rng);
    // And through g's own weights.
    let f2 = || f();
    let g2w = model::weights::named(&m, "g2.w").expect("g2.w");
    check_grad(&g2w, &f2, 10, &mut rng);
    let g1w = model::weights::named(&m, "g1.w").expect("g1.w");
    check_grad(&g1w, &f2, 10, &mut rng);
}

#[test]
fn communication_attention_gradients_match_finite_differences() {
    let dev = Device::Cpu;
    let m = model64(Comm::Att);
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let (b, l, n) = (2, 3, 4);
    let msgs = Var::from_tensor(&rand_tensor(&[b, l, n, CHANNELS], &mut rng, &dev)).unwrap();
    let own = Tensor::from_vec(vec![0.0f64, 1.0, 0.0, 1.0, 0.0, 0.0], (b, l), &dev).unwrap();
    let w = rand_tensor(&[b, n, CHANNELS], &mut rng, &dev);
    let f = || {
        m.receive(msgs.as_tensor(), &own)
            .unwrap()
            .mul(&w)
            .unwrap()
            .sum_all()
            .unwrap()
    };
    check_grad(&msgs, &f, 12, &mut rng);
    for name in ["cq.w", "ck.w", "cv.w", "ck.b"] {
        let v = model::weights::named(&m, name).expect("param");
        check_grad(&v, &f, 6, &mut rng);
    }
}

#[test]
fn whole_forward_gradient_matches_finite_differences() {
    // The LSTM, encoder and decoder are candle primitives; one end-to-end check covers the glue.
    let dev = Device::Cpu;
    let m = model64(Comm::Att);
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let g = ring(6, 1);
    let input = GraphInput::from_env_graph(&g);
    let gb = m.batch(&[&input]).unwrap();
    let s1 = m.prepare(&gb).unwrap();
    let x = rand_tensor(&[1, 6, HOME_FEATURES], &mut rng, &dev);
    let u = rand_tensor(&[1, 6, CHANNELS], &mut rng, &dev);
    let bias = choice_bias(
        &[true, false, true, true, true, true],
        1,
        6,
        DType::F64,
        &dev,
    )
    .unwrap();
    let names = ["lstm0.wih", "lstm1.whh", "enc.w", "q.w", "dec.w"];
    check_choice_grads(&m, &gb, &s1, [&x, &u, &bias], 2, &names, &mut rng);
}

/// Finite-difference checks of the log-probability of choice `col` (K = 2) with respect to the
/// named parameters; `inputs` are the observations, the messages and the choice bias.
fn check_choice_grads(
    m: &Marvin,
    gb: &model::GraphBatch,
    s1: &Option<Tensor>,
    inputs: [&Tensor; 3],
    col: usize,
    names: &[&str],
    rng: &mut ChaCha8Rng,
) {
    let [x, u, bias] = inputs;
    let f = || {
        let out = m.forward(gb, s1.as_ref(), x, u, bias, Some(2)).unwrap();
        let lp = model::log_softmax_last(&out.logits).unwrap();
        lp.narrow(1, col, 1).unwrap().sum_all().unwrap()
    };
    for name in names {
        let v = model::weights::named(m, name).expect("param");
        check_grad(&v, &f, 5, rng);
    }
}

#[test]
fn retire_head_gradient_matches_finite_differences() {
    // The retire logit is the mean of X^(K) over the real nodes only: a padded second graph
    // must not change it, and its gradient reaches the head and the layers below.
    let dev = Device::Cpu;
    let cfg = ModelConfig {
        seed: 5,
        retire: true,
        ..ModelConfig::default()
    };
    let m = Marvin::new(cfg, DType::F64, &Device::Cpu).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(6);
    let (small, big) = (ring(5, 1), ring(7, 2));
    let (a, b) = (
        GraphInput::from_env_graph(&small),
        GraphInput::from_env_graph(&big),
    );
    let x1 = rand_tensor(&[1, 5, HOME_FEATURES], &mut rng, &dev);
    let u1 = rand_tensor(&[1, 5, CHANNELS], &mut rng, &dev);
    let alone = {
        let gb = m.batch(&[&a]).unwrap();
        let s1 = m.prepare(&gb).unwrap();
        let bias = choice_bias(&[true; 6], 1, 6, DType::F64, &dev).unwrap();
        let o = m.forward(&gb, s1.as_ref(), &x1, &u1, &bias, None).unwrap();
        assert_eq!(o.logits.dims(), &[1, 6]);
        o.logits.to_vec2::<f64>().unwrap()[0][5]
    };
    let gb = m.batch(&[&a, &b]).unwrap();
    let s1 = m.prepare(&gb).unwrap();
    let pad = |t: &Tensor, c: usize| {
        let junk = rand_tensor(&[1, 2, c], &mut ChaCha8Rng::seed_from_u64(9), &dev);
        let second = rand_tensor(&[1, 7, c], &mut ChaCha8Rng::seed_from_u64(10), &dev);
        Tensor::cat(&[&Tensor::cat(&[t, &junk], 1).unwrap(), &second], 0).unwrap()
    };
    let x = pad(&x1, HOME_FEATURES);
    let u = pad(&u1, CHANNELS);
    let mut flags = vec![true; 16];
    flags[5] = false; // padding of graph 0
    flags[6] = false;
    let bias = choice_bias(&flags, 2, 8, DType::F64, &dev).unwrap();
    let o = m.forward(&gb, s1.as_ref(), &x, &u, &bias, None).unwrap();
    let batched = o.logits.to_vec2::<f64>().unwrap()[0][7];
    assert!(
        (batched - alone).abs() < 1e-9,
        "retire logit {batched} batched vs {alone} alone"
    );
    let names = ["ret.w", "ret.b", "dec.w", "lstm1.wih", "enc.w"];
    check_choice_grads(&m, &gb, &s1, [&x, &u, &bias], 7, &names, &mut rng);
}

/// A network with a retire head whose bias is `bias` (large: it wants to retire).
fn retiring_model(seed: u64, bias: f32) -> Marvin {
    let cfg = ModelConfig {
        seed,
        retire: true,
        ..ModelConfig::default()
    };
    let m = Marvin::new(cfg, DType::F32, &Device::Cpu).unwrap();
    set_retire_bias(&m, bias);
    m
}

/// Sets the retire head's bias (the network's variables are shared with its clones).
fn set_retire_bias(m: &Marvin, bias: f32) {
    model::weights::named(m, "ret.b")
        .expect("ret.b")
        .set(&Tensor::new(&[bias], &Device::Cpu).unwrap())
        .unwrap();
}

#[test]
fn retire_never_strands_the_fleet() {
    // A head that always wants to retire: every agent leaves except the last one still
    // working, which maps everything; retired agents never left their start.
    let m = retiring_model(7, 50.0);
    let g = ring(20, 3);
    for agents in [2, 3] {
        for fast in [true, false] {
            let mut p = MarvinPolicy::new(
                m.clone(),
                PolicyOptions {
                    fast,
                    ..PolicyOptions::default()
                },
            );
            let env = Env::new(&g, setup(&g, agents, 4)).unwrap();
            let r = env.run(&mut p, Execution::Async).expect("completes");
            let working: Vec<f64> = r
                .agent_times_s
                .iter()
                .copied()
                .filter(|&t| t > 0.0)
                .collect();
            assert_eq!(
                working.len(),
                1,
                "{agents} agents, fast {fast}: {:?}",
                r.agent_times_s
            );
            assert!((r.gini - (1.0 - 1.0 / agents as f64)).abs() < 1e-9);
        }
    }
    // Every agent works with retiring switched off (scenario `[policy] retire = false`), and
    // with a head that never wants to retire, as without the head.
    let all_work = |opts: PolicyOptions| {
        let mut p = MarvinPolicy::new(m.clone(), opts);
        let r = Env::new(&g, setup(&g, 3, 4))
            .unwrap()
            .run(&mut p, Execution::Async)
            .unwrap();
        assert!(
            r.agent_times_s.iter().all(|&t| t > 0.0),
            "{:?}",
            r.agent_times_s
        );
    };
    all_work(PolicyOptions {
        retire: false,
        ..PolicyOptions::default()
    });
    // A head that never wants to retire.
    set_retire_bias(&m, -50.0);
    all_work(PolicyOptions::default());
}

/// Counts the retirements a policy decides.
struct Retirements {
    inner: MarvinPolicy,
    count: usize,
}

impl Policy for Retirements {
    fn name(&self) -> &str {
        "retirements"
    }
    fn reset(&mut self, env: &Env<'_>) -> marvin::error::Result<()> {
        self.inner.reset(env)
    }
    fn act(&mut self, env: &Env<'_>, agent: usize) -> marvin::error::Result<Option<usize>> {
        let a = self.inner.act(env, agent)?;
        self.count += usize::from(a.is_none());
        Ok(a)
    }
    fn observe(&mut self, env: &Env<'_>, agent: usize) {
        self.inner.observe(env, agent);
    }
}

#[test]
fn best_of_samples_drives_its_cheapest_sample_retirements_included() {
    // A retire head that often retires: the replay must retire where the sample did, so the
    // driven cost is exactly the cheapest of the same sampled rollouts.
    let m = retiring_model(13, 1.0);
    let g = ring(20, 5);
    let mut retired = 0;
    for seed in 0..6 {
        let env = Env::new(&g, setup(&g, 3, seed)).unwrap();
        let opts = PolicyOptions {
            sample: true,
            seed,
            ..PolicyOptions::default()
        };
        let mut p = Retirements {
            inner: MarvinPolicy::new(m.clone(), opts.clone()),
            count: 0,
        };
        let runs: Vec<_> = (0..8)
            .map(|_| {
                p.count = 0;
                let r = env.clone().run(&mut p, Execution::Async).unwrap();
                (r.cost_h, p.count)
            })
            .collect();
        let best = runs.iter().min_by(|a, b| a.0.total_cmp(&b.0)).unwrap();
        retired += best.1;
        let mut b = model::learned::BestOfSamples::new(MarvinPolicy::new(m.clone(), opts), 8);
        let r = env.run(&mut b, Execution::Async).unwrap();
        assert_eq!(r.cost_h, best.0, "seed {seed}");
    }
    assert!(
        retired > 0,
        "no best sample retired an agent: retirements are not covered"
    );
}

fn setup(g: &EnvGraph, agents: usize, seed: u64) -> EpisodeSetup {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    EpisodeSetup {
        starts: (0..agents).collect(),
        passes: (0..g.n).map(|_| rng.random_range(1..=3)).collect(),
        congestion: Congestion {
            rho: (0..g.n).map(|_| rng.random_range(0.0..1.0)).collect(),
            step_flows: Vec::new(),
        },
    }
}

#[test]
fn masking_never_selects_a_mapped_segment() {
    for variant in [
        Variant::Marvin,
        Variant::Nolstm,
        Variant::Gat,
        Variant::Gvin,
    ] {
        for comm in [Comm::Att, Comm::Mean, Comm::Max, Comm::None] {
            let cfg = ModelConfig {
                variant,
                comm,
                seed: 9,
                ..ModelConfig::default()
            };
            let m = Marvin::new(cfg, DType::F32, &Device::Cpu).unwrap();
            let g = ring(12, 5);
            for sample in [false, true] {
                let mut p = MarvinPolicy::new(
                    m.clone(),
                    PolicyOptions {
                        sample,
                        seed: 1,
                        ..PolicyOptions::default()
                    },
                );
                let env = Env::new(&g, setup(&g, 2, 3)).unwrap();
                p.reset(&env).unwrap();
                let (scores, _) = p.scores(&env, 0).unwrap();
                for (v, &score) in scores.iter().enumerate().take(g.n) {
                    if env.is_mapped(v) {
                        assert!(score < -1e8, "mapped segment {v} has score {score}");
                    }
                }
                // Env::run fails if a mapped segment is ever chosen.
                let r = Env::new(&g, setup(&g, 2, 3))
                    .unwrap()
                    .run(&mut p, Execution::Async)
                    .unwrap();
                assert!(r.cost_h > 0.0);
            }
        }
    }
}

#[test]
fn padded_batch_equals_single_graphs_and_chunked_equals_prepared() {
    let m = Marvin::new(ModelConfig::default(), DType::F64, &Device::Cpu).unwrap();
    let dev = Device::Cpu;
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let ga = ring(5, 1);
    let gb_ = ring(8, 2);
    let ia = GraphInput::from_env_graph(&ga);
    let ib = GraphInput::from_env_graph(&gb_);
    let xa = rand_tensor(&[1, 5, HOME_FEATURES], &mut rng, &dev);
    let xb = rand_tensor(&[1, 8, HOME_FEATURES], &mut rng, &dev);
    let ua = rand_tensor(&[1, 5, CHANNELS], &mut rng, &dev);
    let ub = rand_tensor(&[1, 8, CHANNELS], &mut rng, &dev);
    let single = |i: &GraphInput, x: &Tensor, u: &Tensor, n: usize, chunked: bool| {
        let gb = m.batch(&[i]).unwrap();
        let s1 = m.prepare(&gb).unwrap();
        let bias = choice_bias(&vec![true; n], 1, n, DType::F64, &dev).unwrap();
        let s = if chunked { None } else { s1.as_ref() };
        let o = m.forward(&gb, s, x, u, &bias, None).unwrap();
        o.logits.flatten_all().unwrap().to_vec1::<f64>().unwrap()
    };
    let la = single(&ia, &xa, &ua, 5, false);
    let lb = single(&ib, &xb, &ub, 8, false);
    let lb_chunk = single(&ib, &xb, &ub, 8, true);
    for (p, q) in lb.iter().zip(&lb_chunk) {
        assert!((p - q).abs() < 1e-9, "chunked {q} vs prepared {p}");
    }
    // Batch of both, the first padded from 5 to 8 nodes.
    let gbatch = m.batch(&[&ia, &ib]).unwrap();
    let s1 = m.prepare(&gbatch).unwrap();
    let x = Tensor::cat(&[&xa.pad_with_zeros(1, 0, 3).unwrap(), &xb], 0).unwrap();
    let u = Tensor::cat(&[&ua.pad_with_zeros(1, 0, 3).unwrap(), &ub], 0).unwrap();
    let mut valid = vec![true; 16];
    for v in &mut valid[5..8] {
        *v = false;
    }
    let bias = choice_bias(&valid, 2, 8, DType::F64, &dev).unwrap();
    let o = m
        .forward(&gbatch, s1.as_ref(), &x, &u, &bias, None)
        .unwrap();
    let rows: Vec<Vec<f64>> = o.logits.to_vec2().unwrap();
    for v in 0..5 {
        assert!((rows[0][v] - la[v]).abs() < 1e-9);
    }
    for v in 0..8 {
        assert!((rows[1][v] - lb[v]).abs() < 1e-9);
    }
}

#[test]
fn weights_round_trip_and_parameter_budget() {
    let m = Marvin::new(ModelConfig::default(), DType::F32, &Device::Cpu).unwrap();
    let kb = m.parameter_count() as f64 * 4.0 / 1e6;
    assert!(kb > 0.02 && kb < 0.06, "{kb} MB of parameters");
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("w.safetensors");
    model::save(&m, &p, &[("note", "test".into())]).unwrap();
    let (back, meta) = model::load(&p).unwrap();
    assert_eq!(meta.get("note").map(String::as_str), Some("test"));
    assert_eq!(back.config, m.config);
    for ((n1, a), (_, b)) in m.named_vars().iter().zip(back.named_vars().iter()) {
        let a: Vec<f32> = a.flatten_all().unwrap().to_vec1().unwrap();
        let b: Vec<f32> = b.flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(a, b, "{n1}");
    }
    std::fs::write(&p, b"garbage").unwrap();
    assert!(model::load(&p).is_err());
}

#[test]
fn shipped_weights_load_and_run() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("models");
    let g = ring(20, 11);
    let mut found = 0;
    for name in ["marvin-il", "marvin-rl", "gvin", "gat"] {
        let p = dir.join(format!("{name}.safetensors"));
        assert!(p.exists(), "{} is not shipped", p.display());
        found += 1;
        let (m, meta) = model::load(&p).expect("shipped weights load");
        assert!(meta.contains_key("mode"), "{name}: no provenance metadata");
        let mut pol = MarvinPolicy::new(m, PolicyOptions::default());
        let r = Env::new(&g, setup(&g, 2, 1))
            .unwrap()
            .run(&mut pol, Execution::Async)
            .expect("runs");
        assert!(r.cost_h.is_finite() && r.cost_h > 0.0);
    }
    eprintln!("{found} shipped weights files checked");
}

#[test]
fn fast_path_matches_candle() {
    for (variant, comm, retire, hidden, inputs) in [
        (Variant::Marvin, Comm::Att, false, 16, Inputs::Home),
        (Variant::Marvin, Comm::Att, true, 16, Inputs::Home),
        (Variant::Gat, Comm::Mean, false, 16, Inputs::Home),
        (Variant::Gvin, Comm::Max, true, 16, Inputs::Home),
        (Variant::Nolstm, Comm::None, false, 16, Inputs::Home),
        (Variant::Marvin, Comm::Att, true, 32, Inputs::Home),
        (Variant::Gat, Comm::Att, false, 64, Inputs::Home),
        (Variant::Marvin, Comm::Att, true, 64, Inputs::Plan),
    ] {
        let cfg = ModelConfig {
            variant,
            comm,
            seed: 21,
            retire,
            hidden,
            inputs,
            ..ModelConfig::default()
        };
        let m = Marvin::new(cfg, DType::F32, &Device::Cpu).unwrap();
        if inputs == Inputs::Plan {
            set_hint(&m, [0.7, 0.3]);
        }
        let g = ring(30, 8);
        let mk = |fast| {
            MarvinPolicy::new(
                m.clone(),
                PolicyOptions {
                    fast,
                    ..PolicyOptions::default()
                },
            )
        };
        let (mut a, mut b) = (mk(true), mk(false));
        let mut env = Env::new(&g, setup(&g, 3, 2)).unwrap();
        a.reset(&env).unwrap();
        b.reset(&env).unwrap();
        // Give agent 1 a message first, so the communication path carries data.
        a.act(&env, 1).unwrap();
        b.act(&env, 1).unwrap();
        a.observe(&env, 1);
        b.observe(&env, 1);
        let (sa, ma) = a.scores(&env, 0).unwrap();
        let (sb, mb) = b.scores(&env, 0).unwrap();
        assert_eq!(sa.len(), 30 + usize::from(retire));
        for (x, y) in sa.iter().zip(&sb).chain(ma.iter().zip(&mb)) {
            assert!(
                (x - y).abs() < 1e-4 * (1.0 + x.abs()),
                "{variant:?}/{comm:?}: fast {x} vs candle {y}"
            );
        }
        env = Env::new(&g, setup(&g, 3, 2)).unwrap();
        let ra = env.clone().run(&mut a, Execution::Async).unwrap();
        let rb = env.run(&mut b, Execution::Async).unwrap();
        assert_eq!(
            ra.routes, rb.routes,
            "{variant:?}/{comm:?}: different decisions"
        );
    }
}

/// Sets the weights of a `plan` network's two plan columns on its logits.
fn set_hint(m: &Marvin, w: [f32; 2]) {
    let vars = m.named_vars();
    let (_, var) = vars
        .iter()
        .find(|(n, _)| n == "hint.w")
        .expect("a plan network");
    var.set(
        &Tensor::new(&w, &Device::Cpu)
            .unwrap()
            .to_dtype(var.dtype())
            .unwrap(),
    )
    .unwrap();
}

/// The `plan` inputs: a network whose "plan_next" weight outweighs the rest of its
/// logits is the re-planner (same seed), under every objective, retirements included; with
/// the weight at zero it is not.
#[test]
fn a_plan_network_that_trusts_its_hint_is_the_replanner() {
    let cfg = ModelConfig {
        retire: true,
        hidden: 64,
        inputs: Inputs::Plan,
        seed: 3,
        ..ModelConfig::default()
    };
    let m = Marvin::new(cfg, DType::F32, &Device::Cpu).unwrap();
    assert_eq!(m.config.features(), PLAN_FEATURES);
    let g = ring(24, 5);
    let run = |p: &mut dyn Policy, objective: Objective, agents: usize| {
        Env::new(&g, setup(&g, agents, 7))
            .unwrap()
            .with_objective(objective)
            .run(p, Execution::Async)
            .unwrap()
    };
    let policy = |m: &Marvin| {
        MarvinPolicy::new(
            m.clone(),
            PolicyOptions {
                seed: 11,
                ..PolicyOptions::default()
            },
        )
    };
    let mut differs = 0;
    for objective in Objective::ALL {
        for agents in [1, 3] {
            let replan = run(&mut Replan::new(11), objective, agents);
            differs += usize::from(run(&mut policy(&m), objective, agents).routes != replan.routes);
            set_hint(&m, [1e4, 0.0]);
            let trusting = run(&mut policy(&m), objective, agents);
            set_hint(&m, [0.0, 0.0]);
            assert_eq!(
                trusting.routes, replan.routes,
                "{objective}, {agents} vehicles"
            );
        }
    }
    assert!(differs > 0, "the untrained network is not the re-planner");
}

/// |a − b| and |a| of two gradient vectors (Euclidean).
fn distance(a: &[f64], b: &[f64]) -> (f64, f64) {
    let norm = a.iter().map(|x| x * x).sum::<f64>().sqrt();
    let diff = a
        .iter()
        .zip(b)
        .map(|(x, y)| (x - y).powi(2))
        .sum::<f64>()
        .sqrt();
    (diff, norm)
}

#[test]
fn fused_f32_kernel_matches_the_f64_reference_with_gradients() {
    // f32 networks run g as one fused kernel with a hand-written backward pass; f64 networks
    // run it as candle operations (checked against finite differences above). Same weights,
    // padded batch of two graphs: logits and every parameter gradient must agree.
    let dev = Device::Cpu;
    for variant in [Variant::Marvin, Variant::Gvin] {
        let cfg = ModelConfig {
            variant,
            seed: 5,
            ..ModelConfig::default()
        };
        let m64 = Marvin::new(cfg, DType::F64, &dev).unwrap();
        let bytes = model::save_bytes(&m64, &[]).unwrap();
        let m32 = model::load_bytes(std::path::Path::new("mem"), &bytes, DType::F32, &dev)
            .unwrap()
            .0;
        let ga = ring(5, 3);
        let gbg = ring(9, 4);
        let ia = GraphInput::from_env_graph(&ga);
        let ib = GraphInput::from_env_graph(&gbg);
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let x = rand_tensor(&[2, 9, HOME_FEATURES], &mut rng, &dev);
        let u = rand_tensor(&[2, 9, CHANNELS], &mut rng, &dev);
        let mut valid = vec![true; 18];
        for v in &mut valid[5..9] {
            *v = false;
        }
        valid[11] = false;
        let run = |m: &Marvin, dt: DType| {
            let gb = m.batch(&[&ia, &ib]).unwrap();
            let s1 = m.prepare(&gb).unwrap();
            let bias = choice_bias(&valid, 2, 9, dt, &dev).unwrap();
            let out = m
                .forward(
                    &gb,
                    s1.as_ref(),
                    &x.to_dtype(dt).unwrap(),
                    &u.to_dtype(dt).unwrap(),
                    &bias,
                    Some(3),
                )
                .unwrap();
            let lp = model::log_softmax_last(&out.logits).unwrap();
            let loss = (lp.narrow(1, 2, 1).unwrap().sum_all().unwrap()
                + lp.narrow(1, 7, 1).unwrap().sum_all().unwrap())
            .unwrap();
            let grads = loss.backward().unwrap();
            let logits: Vec<f64> = out
                .logits
                .to_dtype(DType::F64)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap();
            let g: Vec<(String, Vec<f64>)> = m
                .named_vars()
                .into_iter()
                .map(|(name, v)| {
                    // Parameters the loss does not reach (message head, unused variant parts)
                    // have no gradient: an empty list, compared like the others.
                    let g = grads.get(v.as_tensor()).map_or_else(Vec::new, |t| {
                        t.to_dtype(DType::F64)
                            .unwrap()
                            .flatten_all()
                            .unwrap()
                            .to_vec1()
                            .unwrap()
                    });
                    (name, g)
                })
                .collect();
            (logits, g)
        };
        let (l64, g64) = run(&m64, DType::F64);
        let (l32, g32) = run(&m32, DType::F32);
        let (lref, gref) = run(&m32.clone().without_fused_kernel(), DType::F32);
        // Fused against candle, both f32: only summation order differs.
        for ((name, a), (_, b)) in gref.iter().zip(&g32) {
            assert_eq!(
                a.len(),
                b.len(),
                "{variant:?} {name}: gradient present in only one"
            );
            let (diff, norm) = distance(a, b);
            assert!(
                diff <= 1e-4 * norm + 1e-6,
                "{variant:?} {name}: fused vs candle f32 |d| = {diff:e}, |g| = {norm:e}"
            );
        }
        for (a, b) in lref.iter().zip(&l32) {
            assert!((a - b).abs() < 1e-5 * (1.0 + a.abs()), "logit: {a} vs {b}");
        }
        for (k, (a, b)) in l64.iter().zip(&l32).enumerate() {
            if valid[k] {
                assert!(
                    (a - b).abs() < 1e-4 * (1.0 + a.abs()),
                    "logit {k}: {a} vs {b}"
                );
            }
        }
        let mut nonzero = 0;
        for ((name, a), (_, b)) in g64.iter().zip(&g32) {
            assert_eq!(
                a.len(),
                b.len(),
                "{variant:?} {name}: gradient present in only one"
            );
            // f32 against f64 through K iterations: compare each parameter's gradient as a
            // vector; candle's own f32 path is as far from f64 (checked when this was written).
            let (diff, norm) = distance(a, b);
            assert!(
                diff <= 1e-2 * norm + 1e-6,
                "{variant:?} {name}: |f64 - f32| = {diff:e}, |f64| = {norm:e}"
            );
            if a.iter().any(|x| x.abs() > 1e-6) {
                nonzero += 1;
            }
        }
        assert!(
            nonzero >= 8,
            "{variant:?}: only {nonzero} parameters got a gradient"
        );
    }
}

/// A fresh f32 network of the default configuration.
fn default_net() -> marvin::model::Marvin {
    marvin::model::Marvin::new(
        marvin::model::ModelConfig::default(),
        DType::F32,
        &Device::Cpu,
    )
    .expect("network")
}

/// Writes `net`'s tensors as a weights file whose metadata is `meta` with `config` as the
/// network configuration, bypassing `model::save` (which would describe the network as it is).
fn write_with_config(
    net: &marvin::model::Marvin,
    config: &marvin::model::ModelConfig,
    mut meta: std::collections::HashMap<String, String>,
    path: &Path,
) {
    meta.insert(
        "marvin_config".to_string(),
        serde_json::to_string(config).expect("json"),
    );
    let tensors: Vec<(String, Tensor)> = net
        .named_vars()
        .into_iter()
        .map(|(n, v)| (n, v.as_detached_tensor()))
        .collect();
    let named = tensors.iter().map(|(n, t)| (n.as_str(), t));
    let bytes = safetensors::tensor::serialize(named, Some(meta)).expect("serialise");
    std::fs::write(path, bytes).expect("write");
}

/// A bit-flipped weights file (its checksum fails), NaN weights, and weights whose configuration
/// says GAT but whose tensors are MARVIN's are each refused, naming the file; and a method name
/// must match its file's variant.
#[test]
fn damaged_or_mismatched_weights_are_refused() {
    let dir = tempfile::tempdir().expect("tempdir");
    let net = default_net();
    let path = dir.path().join("w.safetensors");
    marvin::model::save(&net, &path, &[]).expect("save");
    let good = std::fs::read(&path).expect("read");
    marvin::model::load(&path).expect("an intact file loads");
    // A flipped bit in the tensor data (the last bytes of the file are tensor values).
    let mut flipped = good.clone();
    let last = flipped.len() - 3;
    flipped[last] ^= 0x10;
    std::fs::write(&path, &flipped).expect("write");
    let e = marvin::model::load(&path).expect_err("flipped").to_string();
    assert!(e.contains("w.safetensors") && e.contains("checksum"), "{e}");

    // NaN weights.
    let (name, var) = net.named_vars().into_iter().next().expect("a parameter");
    let nan = Tensor::full(f32::NAN, var.dims(), &Device::Cpu).expect("tensor");
    var.set(&nan).expect("set");
    marvin::model::save(&net, &path, &[]).expect("save");
    let e = marvin::model::load(&path).expect_err("NaN").to_string();
    assert!(e.contains(&name) && e.contains("NaN"), "{e}");

    // MARVIN's tensors under a GAT configuration. The variants share one set of parameter
    // names and shapes, so only the checksum, which covers the configuration, can tell.
    let marvin = default_net();
    marvin::model::save(&marvin, &path, &[]).expect("save");
    let (_, sealed) = marvin::model::load(&path).expect("loads");
    let gat_config = marvin::model::ModelConfig {
        variant: marvin::model::Variant::Gat,
        ..marvin::model::ModelConfig::default()
    };
    write_with_config(&marvin, &gat_config, sealed, &path);
    let e = marvin::model::load(&path)
        .expect_err("mismatch")
        .to_string();
    assert!(e.contains("checksum"), "{e}");

    // gvin.safetensors given to the method marvin-rl.
    let gvin = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/gvin.safetensors");
    let (g, _) = marvin::model::load(&gvin).expect("shipped gvin");
    let e = marvin::model::learned::check_variant("marvin-rl", &g, &gvin)
        .expect_err("wrong variant")
        .to_string();
    assert!(e.contains("Gvin") && e.contains("marvin-rl"), "{e}");
    marvin::model::learned::check_variant("gvin", &g, &gvin).expect("its own method");
    marvin::model::learned::check_variant("marvin", &g, &gvin).expect("any file");
    // A MARVIN network without the plan inputs given to the method marvin-plan.
    let rl = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/paper/marvin-rl.safetensors");
    let (m, _) = marvin::model::load(&rl).expect("shipped paper/marvin-rl");
    let e = marvin::model::learned::check_variant("marvin-plan", &m, &rl)
        .expect_err("no plan inputs")
        .to_string();
    assert!(e.contains("plan inputs") && e.contains("route"), "{e}");
}

/// Every shipped weights file carries its checksum (so a damaged copy is noticed).
#[test]
fn shipped_weights_are_sealed() {
    let models = Path::new(env!("CARGO_MANIFEST_DIR")).join("models");
    let mut seen = 0;
    for e in std::fs::read_dir(&models).expect("models/") {
        let p = e.expect("entry").path();
        if p.extension().and_then(|x| x.to_str()) == Some("safetensors") {
            let (_, meta) = marvin::model::load(&p).expect("loads");
            assert!(
                meta.contains_key("crc32"),
                "{} has no checksum",
                p.display()
            );
            seen += 1;
        }
    }
    assert!(seen >= 4, "only {seen} weights files");
}

/// Counts that would never finish are refused before any work: `iterations = 1e9` in a weights
/// file's metadata, `eval --iterations 1e8` and `--sample 1e8`.
#[test]
fn absurd_iteration_and_sample_counts_are_refused() {
    let dir = tempfile::tempdir().expect("tempdir");
    let net = default_net();
    let huge = marvin::model::ModelConfig {
        iterations: 1_000_000_000,
        ..marvin::model::ModelConfig::default()
    };
    let path = dir.path().join("huge.safetensors");
    write_with_config(&net, &huge, std::collections::HashMap::new(), &path);
    let e = marvin::model::load(&path).expect_err("refused").to_string();
    assert!(e.contains("iterations") && e.contains("1000000000"), "{e}");

    let models = Path::new(env!("CARGO_MANIFEST_DIR")).join("models");
    let methods = vec![marvin::policy::Method::Learned(
        marvin::policy::Network::MarvinRl,
    )];
    let objective = marvin::objective::Objective::FleetHours;
    let load = |iterations, samples| {
        {
            let models = marvin::project::models(Some(&models));
            marvin::model::Learned::load(&methods, None, (&models, objective), iterations, samples)
        }
        .map(|_| ())
        .map_err(|e| e.to_string())
    };
    let e = load(Some(100_000_000), 0).expect_err("iterations");
    assert!(e.contains("--iterations"), "{e}");
    let e = load(None, 100_000_000).expect_err("samples");
    assert!(e.contains("--sample"), "{e}");
    assert!(load(Some(10), 8).is_ok());
}

/// A network copied into one that reads more columns (`paper` → `home` → `fleet` → `route`, and
/// `paper` → `fleet` at once) computes the same logits whatever the new columns hold, since
/// their encoder rows start at zero; and a weights file without `inputs` in its configuration
/// (written before the home column) reads as `paper`.
#[test]
fn a_network_widened_to_more_columns_keeps_its_function() {
    let dev = Device::Cpu;
    let net = |inputs: Inputs, seed: u64| {
        let cfg = ModelConfig {
            inputs,
            seed,
            ..ModelConfig::default()
        };
        Marvin::new(cfg, DType::F64, &dev).unwrap()
    };
    let paper = net(Inputs::Paper, 4);
    let (home, fleet, fleet_from_paper, route, plan) = (
        net(Inputs::Home, 8),
        net(Inputs::Fleet, 9),
        net(Inputs::Fleet, 10),
        net(Inputs::Route, 11),
        net(Inputs::Plan, 12),
    );
    assert_eq!(home.config.features(), NODE_FEATURES + 1);
    assert_eq!(fleet.config.features(), FLEET_FEATURES);
    assert_eq!(route.config.features(), ROUTE_FEATURES);
    let every = paper.named_vars().len();
    assert_eq!(home.copy_shared(&paper).unwrap(), every, "paper → home");
    assert_eq!(fleet.copy_shared(&home).unwrap(), every, "home → fleet");
    assert_eq!(
        fleet_from_paper.copy_shared(&paper).unwrap(),
        every,
        "paper → fleet"
    );
    assert_eq!(route.copy_shared(&fleet).unwrap(), every, "fleet → route");
    // The plan network's `hint.w` has no source: it stays zero.
    assert_eq!(plan.copy_shared(&route).unwrap(), every, "route → plan");
    assert_eq!(plan.named_vars().len(), every + 1);
    let g = ring(7, 2);
    let input = GraphInput::from_env_graph(&g);
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let x10 = rand_tensor(&[1, 7, NODE_FEATURES], &mut rng, &dev);
    let homes = rand_tensor(&[1, 7, 1], &mut rng, &dev);
    let x11 = Tensor::cat(&[&x10, &homes], 2).unwrap();
    let fleet_columns = rand_tensor(&[1, 7, FLEET_FEATURES - HOME_FEATURES], &mut rng, &dev);
    let x13 = Tensor::cat(&[&x11, &fleet_columns], 2).unwrap();
    let route_columns = rand_tensor(&[1, 7, ROUTE_FEATURES - FLEET_FEATURES], &mut rng, &dev);
    let x15 = Tensor::cat(&[&x13, &route_columns], 2).unwrap();
    let plan_columns = rand_tensor(&[1, 7, PLAN_FEATURES - ROUTE_FEATURES], &mut rng, &dev);
    let x17 = Tensor::cat(&[&x15, &plan_columns], 2).unwrap();
    let u = rand_tensor(&[1, 7, CHANNELS], &mut rng, &dev);
    let bias = choice_bias(&[true; 7], 1, 7, DType::F64, &dev).unwrap();
    let logits = |m: &Marvin, x: &Tensor| {
        let gb = m.batch(&[&input]).unwrap();
        let s1 = m.prepare(&gb).unwrap();
        let o = m.forward(&gb, s1.as_ref(), x, &u, &bias, None).unwrap();
        o.logits.flatten_all().unwrap().to_vec1::<f64>().unwrap()
    };
    let want = logits(&paper, &x10);
    for (m, x, what) in [
        (&home, &x11, "home"),
        (&fleet, &x13, "fleet"),
        (&fleet_from_paper, &x13, "fleet from paper"),
        (&route, &x15, "route from fleet"),
        (&plan, &x17, "plan from route"),
    ] {
        for (a, b) in want.iter().zip(logits(m, x)) {
            assert!((a - b).abs() < 1e-12, "{what}: {a} vs {b}");
        }
    }
    // The configuration of a file from before the home column has no `inputs`.
    let legacy: ModelConfig = serde_json::from_str(
        r#"{"variant":"marvin","comm":"att","iterations":5,"hidden":16,"channels":16,"seed":0}"#,
    )
    .unwrap();
    assert_eq!(legacy.inputs, Inputs::Paper);
    assert_eq!(ModelConfig::default().inputs, Inputs::Home);
}

/// Wider channels: a network widened from 16 to 32 or 64 computes the same logits and
/// messages as the one it came from, and the new units are not stuck at their start: the loss
/// has a gradient on Q's new columns and on the rows from the new units into the decoder.
#[test]
fn a_widened_network_keeps_its_function_and_can_learn_with_its_new_units() {
    let dev = Device::Cpu;
    for (variant, hidden) in [(Variant::Marvin, 32), (Variant::Gat, 64)] {
        let narrow = Marvin::new(
            ModelConfig {
                variant,
                retire: true,
                seed: 6,
                ..ModelConfig::default()
            },
            DType::F64,
            &dev,
        )
        .unwrap();
        let wide = narrow.widened(hidden, 9).unwrap();
        assert_eq!(wide.config.hidden, hidden);
        assert!(wide.parameter_count() > narrow.parameter_count());
        let g = ring(9, 4);
        let input = GraphInput::from_env_graph(&g);
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let x = rand_tensor(&[1, 9, HOME_FEATURES], &mut rng, &dev);
        let u = rand_tensor(&[1, 9, CHANNELS], &mut rng, &dev);
        let bias = choice_bias(&[true; 10], 1, 10, DType::F64, &dev).unwrap();
        let run = |m: &Marvin| {
            let gb = m.batch(&[&input]).unwrap();
            let s1 = m.prepare(&gb).unwrap();
            m.forward(&gb, s1.as_ref(), &x, &u, &bias, None).unwrap()
        };
        let flat = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f64>().unwrap();
        let (a, b) = (run(&narrow), run(&wide));
        let msgs = |m: &Marvin, o: &marvin::model::Forward| flat(&m.message(&o.enc).unwrap());
        for (x, y) in flat(&a.logits)
            .iter()
            .zip(flat(&b.logits))
            .chain(msgs(&narrow, &a).iter().zip(msgs(&wide, &b)))
        {
            assert!((x - y).abs() < 1e-9, "{variant:?} {hidden}: {x} vs {y}");
        }
        // A loss that every logit enters, so that every path has a gradient.
        let lp = marvin::model::log_softmax_last(&b.logits).unwrap();
        let loss = (lp.narrow(1, 2, 1).unwrap().sum_all().unwrap() * -1.0).unwrap();
        let grads = loss.backward().unwrap();
        let vars: std::collections::HashMap<String, &Var> = wide.named_vars().into_iter().collect();
        let grad = |name: &str| {
            let gr = grads.get(vars[name].as_tensor()).expect(name);
            gr.to_vec2::<f64>().unwrap()
        };
        let q_new: f64 = grad("q.w")
            .iter()
            .flat_map(|r| r[16..].iter())
            .map(|v| v.abs())
            .sum();
        let dec_new: f64 = grad("dec.w")[16..].iter().map(|r| r[0].abs()).sum();
        assert!(q_new > 0.0, "{variant:?}: Q's new columns get no gradient");
        assert!(
            dec_new > 0.0,
            "{variant:?}: the decoder's new rows get no gradient"
        );
    }
    let narrow = Marvin::new(ModelConfig::default(), DType::F32, &dev).unwrap();
    let e = narrow.widened(8, 0).expect_err("narrower").to_string();
    assert!(e.contains("narrowed"), "{e}");
    let e = narrow.widened(48, 0).expect_err("no kernel").to_string();
    assert!(e.contains("hidden must be one of"), "{e}");
}

/// A has the shortest cycle through each segment on its diagonal (choosing the
/// segment one is on drives that cycle), as the original code's dense matrix does.
#[test]
fn the_dense_matrix_carries_the_shortest_cycles_on_its_diagonal() {
    let g = ring(6, 5);
    let input = GraphInput::from_env_graph(&g);
    let n = g.n;
    let d = |i: usize, j: usize| {
        if i == j {
            g.cycle_s[i]
        } else {
            g.dist_s[(i, j)]
        }
    };
    let cells: Vec<f64> = (0..n * n).map(|k| d(k / n, k % n)).collect();
    let mean = cells.iter().sum::<f64>() / cells.len() as f64;
    let std = (cells.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / cells.len() as f64).sqrt();
    for i in 0..n {
        // Out along an edge and back by the shortest path, by brute force.
        let cycle = g.out_edges[i]
            .iter()
            .map(|&(u, w)| w + g.dist_s[(u, i)])
            .fold(f64::INFINITY, f64::min);
        assert!((g.cycle_s[i] - cycle).abs() < 1e-9 && cycle > 0.0);
        for j in 0..n {
            let want = (d(i, j) - mean) / std;
            assert!((f64::from(input.dense[i * n + j]) - want).abs() < 1e-5);
        }
    }
}

/// Every per-objective weights file (`models/<objective>/<method>.safetensors`) was trained for
/// the objective its folder names, is the network its method names, reads the home column
/// (`home`, `fleet`, `route` or `plan` inputs), and drives an episode.
#[test]
fn per_objective_weights_match_their_folder() {
    use marvin::model::learned::{check_variant, trained_objective};
    use marvin::objective::Objective;
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("models");
    let g = ring(20, 11);
    let mut found = 0;
    for objective in [Objective::Paper, Objective::FleetHours, Objective::Makespan] {
        for name in ["marvin-il", "marvin-rl", "marvin-plan", "gvin", "gat"] {
            let p = dir
                .join(objective.name())
                .join(format!("{name}.safetensors"));
            if !p.exists() {
                continue;
            }
            found += 1;
            let (m, meta) = model::load(&p).expect("weights load");
            assert_eq!(trained_objective(&meta), objective, "{}", p.display());
            check_variant(name, &m, &p).expect("the method's variant");
            assert!(
                matches!(
                    m.config.inputs,
                    Inputs::Home | Inputs::Fleet | Inputs::Route | Inputs::Plan
                ),
                "{}",
                p.display()
            );
            let mut pol = MarvinPolicy::new(m, PolicyOptions::default());
            let r = Env::new(&g, setup(&g, 2, 1))
                .unwrap()
                .with_objective(objective)
                .run(&mut pol, Execution::Async)
                .expect("runs");
            assert!(r.cost_h.is_finite() && r.cost_h > 0.0);
        }
    }
    assert!(found >= 3, "only {found} per-objective weights files");
}

/// A learned method with no file for the objective (and none in the folder itself) is refused
/// with both places named, not with the fallback's bare "No such file".
#[test]
fn a_method_without_weights_names_where_it_looked() {
    use marvin::model::learned::Learned;
    use marvin::objective::Objective;
    let dir = tempfile::tempdir().expect("tempdir");
    let methods = [marvin::policy::Method::Learned(
        marvin::policy::Network::MarvinPlan,
    )];
    let models = marvin::project::models(Some(dir.path()));
    let Err(e) = Learned::load(&methods, None, (&models, Objective::Paper), None, 1) else {
        panic!("loaded weights from an empty folder");
    };
    let e = e.to_string();
    assert!(
        e.contains("marvin-plan has no weights for objective paper"),
        "{e}"
    );
    assert!(e.contains("paper/marvin-plan.safetensors"), "{e}");
    assert!(e.contains("--weights FILE"), "{e}");
}

/// `marvin weights average`: each parameter of the result is the mean of the sources', the
/// result records where it came from, and a network of another shape is refused by name.
#[test]
fn averaged_weights_are_the_mean_of_their_sources() {
    let dir = tempfile::tempdir().expect("tempdir");
    let nets: Vec<Marvin> = [1, 2, 3]
        .into_iter()
        .map(|seed| {
            let config = ModelConfig {
                seed,
                retire: true,
                ..ModelConfig::default()
            };
            Marvin::new(config, DType::F32, &Device::Cpu).expect("network")
        })
        .collect();
    let paths: Vec<std::path::PathBuf> = nets
        .iter()
        .enumerate()
        .map(|(i, net)| {
            let p = dir.path().join(format!("epoch-{i}.safetensors"));
            model::save(net, &p, &[("epoch", i.to_string()), ("mode", "rl".into())]).expect("save");
            p
        })
        .collect();
    let (avg, meta) = model::average(&paths).expect("average");
    assert_eq!(avg.config, nets[0].config);
    let values = |m: &Marvin| -> Vec<Vec<f32>> {
        m.named_vars()
            .iter()
            .map(|(_, v)| v.flatten_all().unwrap().to_vec1().unwrap())
            .collect()
    };
    let sources: Vec<Vec<Vec<f32>>> = nets.iter().map(values).collect();
    let mut differ = 0;
    for (p, got) in values(&avg).iter().enumerate() {
        for (i, x) in got.iter().enumerate() {
            let want = sources.iter().map(|s| s[p][i]).sum::<f32>() / 3.0;
            assert!(
                (x - want).abs() < 1e-6,
                "parameter {p}[{i}]: {x} against {want}"
            );
            differ += usize::from(sources[0][p][i] != sources[1][p][i]);
        }
    }
    assert!(differ > 100, "the sources hardly differ ({differ} values)");
    let from = meta
        .iter()
        .find(|(k, _)| *k == "averaged_from")
        .map(|(_, v)| v.as_str());
    assert_eq!(
        from,
        Some("epoch-0.safetensors@0,epoch-1.safetensors@1,epoch-2.safetensors@2")
    );
    assert!(meta.iter().any(|(k, v)| *k == "mode" && v == "rl"));

    // The shipped 64-wide paper network (route inputs) is another shape.
    let wide = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/paper/marvin-rl.safetensors");
    let mixed = vec![paths[0].clone(), wide];
    let e = model::average(&mixed)
        .expect_err("shapes differ")
        .to_string();
    assert!(
        e.contains("marvin-rl.safetensors") && e.contains("one network shape"),
        "{e}"
    );
    assert!(model::average(&[]).is_err());
}

/// `marvin weights average` and `marvin weights info` on shipped files (the 64-wide `route`
/// networks of fleet-hours and makespan, one shape): the average records its sources, an
/// existing output is never overwritten, and a file that is not weights is refused by name.
#[test]
fn weights_average_and_info_through_the_cli() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let dir = tempfile::tempdir().expect("tempdir");
    let out = dir.path().join("avg.safetensors");
    let marvin = |args: &[&std::ffi::OsStr]| {
        std::process::Command::new(env!("CARGO_BIN_EXE_marvin"))
            .args(args)
            .output()
            .expect("marvin runs")
    };
    let fleet_hours = root.join("models/fleet-hours/marvin-rl.safetensors");
    let makespan = root.join("models/makespan/marvin-rl.safetensors");
    let average = [
        "weights".as_ref(),
        "average".as_ref(),
        "--out".as_ref(),
        out.as_os_str(),
        fleet_hours.as_os_str(),
        makespan.as_os_str(),
    ];
    let o = marvin(&average);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let o = marvin(&[
        "weights".as_ref(),
        "info".as_ref(),
        out.as_os_str(),
        "--json".as_ref(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let doc: serde_json::Value = serde_json::from_slice(&o.stdout).expect("json");
    assert_eq!(doc["config"]["hidden"], 64);
    let from = doc["metadata"]["averaged_from"].as_str().expect("sources");
    assert_eq!(from, "marvin-rl.safetensors@400,marvin-rl.safetensors@100");
    assert!(
        doc["metadata"].get("val_cost_h").is_none(),
        "nothing validated it"
    );

    let again = marvin(&average);
    let e = String::from_utf8_lossy(&again.stderr);
    assert!(
        !again.status.success() && e.contains("never overwritten"),
        "{e}"
    );
    let readme = root.join("README.md");
    let o = marvin(&["weights".as_ref(), "info".as_ref(), readme.as_os_str()]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && e.contains("README.md") && !e.contains("panicked"),
        "{e}"
    );
}

/// A network on a window of a large graph: the window holds the vehicle's segment, its home,
/// the fleet plan's next targets and its nearest unmapped segments, sorted; the episode maps
/// every segment under every objective, the same on every run of one seed, with the shipped
/// networks of both kinds (`route` inputs, and `plan` inputs that the fleet plan fills).
#[test]
fn a_windowed_network_maps_a_large_graph_with_the_fleet_plan() {
    let g = marvin::env::graph::synthetic(220, 3);
    let env = Env::new(&g, setup(&g, 3, 4)).unwrap();
    let mut plan = marvin::policy::FleetPlan::new(&env, 1).expect("plans");
    let tour = plan
        .tour(&env, 1)
        .expect("repairs")
        .expect("work for vehicle 1");
    let nodes = model::window_nodes(&env, 1, &tour, 30, |_| false);
    assert_eq!(nodes.len(), 30);
    assert!(
        nodes.windows(2).all(|w| w[0] < w[1]),
        "{nodes:?} is not sorted"
    );
    for v in [env.position(1), env.start(1)].iter().chain(&tour[..14]) {
        assert!(nodes.contains(v), "{v} is not in the window {nodes:?}");
    }
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("models");
    for (file, objective) in [
        ("paper/marvin-rl", Objective::Paper),
        ("fleet-hours/marvin-plan", Objective::FleetHours),
        ("makespan/marvin-plan", Objective::Makespan),
    ] {
        let (m, _) = model::load(&dir.join(format!("{file}.safetensors"))).expect("shipped");
        let run = || {
            let mut p = MarvinPolicy::new(
                m.clone(),
                PolicyOptions {
                    window: Some(30),
                    seed: 2,
                    ..PolicyOptions::default()
                },
            );
            Env::new(&g, setup(&g, 3, 4))
                .unwrap()
                .with_objective(objective)
                .run(&mut p, Execution::Async)
                .expect("runs")
        };
        let (a, b) = (run(), run());
        assert_eq!(a.unmapped, 0, "{file}: segments left unmapped");
        assert!(a.cost_h.is_finite() && a.cost_h > 0.0, "{file}");
        assert_eq!(a.routes, b.routes, "{file}: one seed, two routes");
    }
}

/// `rollout:prior=K` adds MARVIN's K highest valued open targets to the rollout's candidates:
/// it reads the weights of its network, is refused without them, ranks only the targets its
/// caller leaves open (on a sampled-size graph over the whole graph, on a whole-city-size one
/// over a window around the vehicle), and the rollout that uses it maps every segment with one
/// route per seed.
#[test]
fn a_rollout_prior_ranks_open_targets_and_the_rollout_maps_with_it() {
    use marvin::policy::{CandidatePrior, Method, Network, NoNetworks, PRIOR_NETWORK};
    let method: Method = "rollout:prior=2".parse().expect("parses");
    assert!(method.is_learned());
    assert_eq!(method.network(), Some(PRIOR_NETWORK));
    assert_eq!(PRIOR_NETWORK, Network::MarvinRl);
    let Err(e) = method.build(0, &NoNetworks) else {
        panic!("a prior without weights built")
    };
    assert!(e.to_string().contains("prior"), "{e}");
    let plain: Method = "rollout".parse().expect("parses");
    assert!(!plain.is_learned() && plain.network().is_none());

    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("models");
    let (m, _) = model::load(&dir.join("paper/marvin-rl.safetensors")).expect("shipped");
    for (n, tour_of) in [(24, false), (220, true)] {
        let g = marvin::env::graph::synthetic(n, 3);
        let env = Env::new(&g, setup(&g, 3, 4))
            .unwrap()
            .with_objective(Objective::Paper);
        let tour = if tour_of {
            let mut plan = marvin::policy::FleetPlan::new(&env, 1).expect("plans");
            plan.tour(&env, 1).expect("repairs").expect("work")
        } else {
            Vec::new()
        };
        let mut prior = model::NetworkPrior::new(m.clone(), None, 1);
        prior.reset(&env).expect("resets");
        let open = |v: usize| v.is_multiple_of(2);
        let ranked = prior.rank(&env, 1, &tour, &open, 3).expect("ranks");
        assert_eq!(ranked.len(), 3, "{n} segments: {ranked:?}");
        let mut distinct = ranked.clone();
        distinct.sort_unstable();
        distinct.dedup();
        assert_eq!(
            distinct.len(),
            3,
            "{n} segments: {ranked:?} repeats a target"
        );
        for &v in &ranked {
            assert!(
                open(v) && !env.is_mapped(v),
                "{n} segments: {v} is not open"
            );
        }
        assert!(prior
            .rank(&env, 1, &tour, &|_| false, 3)
            .expect("ranks")
            .is_empty());
    }

    let models = marvin::project::models(Some(&dir));
    let methods = vec![method.clone()];
    let learned =
        marvin::model::Learned::load(&methods, None, (&models, Objective::Paper), None, 0)
            .expect("loads the prior's weights");
    let g = marvin::env::graph::synthetic(24, 5);
    let run = || {
        let mut p = method.build(3, &learned).expect("builds with its prior");
        Env::new(&g, setup(&g, 2, 6))
            .unwrap()
            .with_objective(Objective::Paper)
            .run(&mut *p, Execution::Async)
            .expect("runs")
    };
    let (a, b) = (run(), run());
    assert_eq!(a.unmapped, 0, "segments left unmapped");
    assert!(a.cost_h.is_finite() && a.cost_h > 0.0);
    assert_eq!(a.routes, b.routes, "one seed, two routes");
}
