//! Batched rollouts: every episode of a batch runs [`Env::run`] in its own thread with a policy
//! that forwards each decision to the trainer; the trainer answers all waiting agents with one
//! batched forward pass. The environment stays the only place that knows how to drive.

use crate::model::{choice_flags, may_retire};
use marvin_base::error::{Error, Result};
use marvin_core::env::graph::EnvGraph;
use marvin_core::env::PLAN_FEATURES;
use marvin_core::env::{Env, EpisodeResult, EpisodeSetup, Execution};
use marvin_core::objective::Objective;
use marvin_core::policy::{next_unmapped, PlanHint, Policy, Rollout, RolloutOptions};
use std::collections::VecDeque;
use std::sync::mpsc::{channel, Receiver, Sender};

/// One episode of a batch.
#[derive(Debug, Clone)]
pub struct Slot<'a> {
    /// Its graph.
    pub graph: &'a EnvGraph,
    /// Its hidden draws.
    pub setup: EpisodeSetup,
    /// Who labels its decisions.
    pub teacher: Teacher,
    /// What the episode is judged by (whether agents may retire; the DAgger expert's plans).
    pub objective: Objective,
}

/// Who labels the decisions of an episode.
#[derive(Debug, Clone)]
pub enum Teacher {
    /// Nobody (RL): the network's own choices.
    None,
    /// Each agent's oracle tour as target segments; the agents drive them (IL, teacher forcing).
    Tours(Vec<Vec<usize>>),
    /// The re-planning solver run beside the network (DAgger): it labels, the network drives.
    /// While the network follows it, it keeps its plan, as [`marvin_core::policy::Replan`] does; when
    /// the network goes elsewhere it plans afresh from there at the next decision ([`PlanHint`],
    /// whose plan a `plan` network is also shown). (Re-solving at every
    /// decision instead makes a much worse expert: near-equal tours flip from one decision to
    /// the next, and followed step by step they zigzag.)
    Replan {
        /// Seed of this episode's solver runs.
        seed: u64,
    },
    /// The rollout planner run beside the network (DAgger with `--expert rollout…`): it
    /// labels, the network drives. It scores its candidate moves afresh at every decision
    /// from the fleet's public state, so, unlike [`Teacher::Replan`], it has no plan for the
    /// network to leave.
    Rollout {
        /// Its effort.
        opts: RolloutOptions,
        /// Seed of this episode's worlds and solver runs.
        seed: u64,
    },
}

/// A decision request from one episode.
#[derive(Debug, Clone)]
pub struct Ask {
    /// Slot index.
    pub idx: usize,
    /// Deciding agent.
    pub agent: usize,
    /// Its observation, n rows of the columns the network reads.
    pub obs: Vec<f32>,
    /// Selectable segments (not yet mapped), then, when the network has a retire head, whether
    /// this agent may retire.
    pub valid: Vec<bool>,
    /// The teacher's target, if it has one ([`RETIRE`] when the teacher retires the agent).
    pub target: Option<usize>,
}

/// The retire action in [`Ask::target`] and in the answers of `decide`.
pub const RETIRE: usize = usize::MAX;

enum Event {
    Ask(Ask),
    Done(usize, Result<EpisodeResult>),
}

/// A [`Teacher`] during its episode.
enum Guide {
    None,
    Tours(Vec<VecDeque<usize>>),
    /// The re-planner: its label is the next target of [`Remote::plan`], which keeps the plan
    /// while the network follows it (and, for a `plan` network, is what it is shown).
    Replan,
    Rollout(Box<Rollout>),
}

struct Remote {
    idx: usize,
    tx: Sender<Event>,
    rx: Receiver<usize>,
    guide: Guide,
    retire: bool,
    /// Observation columns the network reads.
    features: usize,
    /// The re-planner's plan, where the teacher is the re-planner or the network reads the
    /// `plan` inputs (one plan serves both).
    plan: Option<PlanHint>,
}

impl Policy for Remote {
    fn name(&self) -> &str {
        "trainee"
    }
    fn act(&mut self, env: &Env<'_>, agent: usize) -> Result<Option<usize>> {
        let retire_label = self.retire && may_retire(env, agent);
        // Where the teacher's tour is done and the agent has no retire head, it goes home
        // before anything is observed or planned.
        let tour = match &mut self.guide {
            Guide::Tours(t) => match next_unmapped(env, &mut t[agent]) {
                Some(v) => Some(v),
                // The teacher retires this agent (its tour is done); a network with a retire
                // head is taught to do the same.
                None if retire_label => Some(RETIRE),
                None => return Ok(None),
            },
            Guide::None | Guide::Replan | Guide::Rollout(_) => None,
        };
        let n = env.graph().n;
        let mut obs = vec![0.0f32; n * self.features];
        env.observe_into(agent, self.features, &mut obs);
        let planned = match self.plan.as_mut() {
            Some(plan) if self.features == PLAN_FEATURES => plan.write(env, agent, &mut obs)?,
            Some(plan) => plan.next(env, agent)?,
            None => None,
        };
        let target = match &mut self.guide {
            Guide::None => None,
            Guide::Tours(_) => tour,
            Guide::Replan => expert_label(planned, retire_label),
            Guide::Rollout(expert) => expert_label(expert.act(env, agent)?, retire_label),
        };
        let valid = choice_flags(env, agent, self.retire);
        let gone = || Error::Model {
            message: "the trainer stopped answering".into(),
        };
        self.tx
            .send(Event::Ask(Ask {
                idx: self.idx,
                agent,
                obs,
                valid,
                target,
            }))
            .map_err(|_| gone())?;
        let a = self.rx.recv().map_err(|_| gone())?;
        let choice = (a != RETIRE).then_some(a);
        if let Some(plan) = self.plan.as_mut() {
            // Where the network went elsewhere, or drove on where the plan had nothing for it
            // (no retire head), the plan no longer fits the fleet and is made afresh.
            plan.chose(agent, choice);
        }
        Ok(choice)
    }
    fn reset(&mut self, env: &Env<'_>) -> Result<()> {
        if let Some(plan) = self.plan.as_mut() {
            plan.reset(env)?;
        }
        match &mut self.guide {
            Guide::Rollout(expert) => expert.reset(env),
            Guide::None | Guide::Tours(_) | Guide::Replan => Ok(()),
        }
    }
}

/// The label of an expert's move: its target, or [`RETIRE`] where it retires the agent and the
/// network may too. Where the network may not retire, the agent has to go on: no label.
fn expert_label(choice: Option<usize>, retire_label: bool) -> Option<usize> {
    choice.or(retire_label.then_some(RETIRE))
}

/// Runs every slot to the end (synchronous round-robin execution); `decide` gets all requests
/// of one round, sorted by slot, and returns one target (or [`RETIRE`]) per request. `retire`:
/// the network has a retire action (its requests carry the retire flag, and teacher retirements
/// become decisions to learn); `features`: the observation columns the network reads.
pub fn rollout(
    slots: &[Slot<'_>],
    retire: bool,
    features: usize,
    decide: impl FnMut(&[Ask]) -> Result<Vec<usize>>,
) -> Result<Vec<EpisodeResult>> {
    std::thread::scope(|s| {
        let (tx, rx) = channel::<Event>();
        let mut replies = Vec::with_capacity(slots.len());
        for (idx, slot) in slots.iter().enumerate() {
            let (rtx, rrx) = channel::<usize>();
            replies.push(rtx);
            let tx = tx.clone();
            let mut remote = Remote::new(idx, slot, tx.clone(), rrx, retire, features);
            let g = slot.graph;
            let setup = slot.setup.clone();
            let objective = slot.objective;
            s.spawn(move || {
                let r = run_episode(g, setup, objective, &mut remote, idx);
                // The trainer may have stopped on an error; nothing is left to tell then.
                let _ = tx.send(Event::Done(idx, r));
            });
        }
        drop(tx);
        serve(&rx, &replies, decide)
    })
}

impl Remote {
    /// The policy of slot `idx`, asking the trainer through `tx` and hearing back on `rx`.
    fn new(
        idx: usize,
        slot: &Slot<'_>,
        tx: Sender<Event>,
        rx: Receiver<usize>,
        retire: bool,
        features: usize,
    ) -> Self {
        Remote {
            idx,
            tx,
            rx,
            guide: Guide::of(&slot.teacher),
            retire,
            features,
            // Seeded as the teacher's solver where there is one: under the re-planner the
            // plan is the expert's, the one the re-planning solver with that seed keeps.
            plan: (features == PLAN_FEATURES || matches!(slot.teacher, Teacher::Replan { .. }))
                .then(|| {
                    PlanHint::new(match &slot.teacher {
                        Teacher::Replan { seed } | Teacher::Rollout { seed, .. } => *seed,
                        Teacher::None | Teacher::Tours(_) => idx as u64,
                    })
                }),
        }
    }
}

impl Guide {
    /// A teacher at the start of its episode.
    fn of(teacher: &Teacher) -> Self {
        match teacher {
            Teacher::None => Guide::None,
            Teacher::Tours(t) => {
                Guide::Tours(t.iter().map(|q| q.iter().copied().collect()).collect())
            }
            Teacher::Replan { .. } => Guide::Replan,
            Teacher::Rollout { opts, seed } => {
                Guide::Rollout(Box::new(Rollout::new("expert", opts.clone(), *seed)))
            }
        }
    }
}

/// Runs episode `idx` with `remote` driving. A panic in the episode (a bad index in its draws
/// or tours) is reported as its result: otherwise the trainer would wait for ever for its next
/// request.
fn run_episode(
    g: &EnvGraph,
    setup: EpisodeSetup,
    objective: Objective,
    remote: &mut Remote,
    idx: usize,
) -> Result<EpisodeResult> {
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        Env::new(g, setup)
            .and_then(|env| env.with_objective(objective).run(remote, Execution::Sync))
    }))
    .unwrap_or_else(|p| {
        Err(Error::Model {
            message: format!(
                "episode {idx} of the batch failed: {}",
                marvin_base::error::panic_text(p.as_ref())
            ),
        })
    })
}

/// The trainer's side of a rollout: round after round, gathers the live episodes' requests,
/// has `decide` answer them and sends each answer back on its slot's `replies` channel, until
/// every episode has ended; then their results, in slot order.
fn serve(
    rx: &Receiver<Event>,
    replies: &[Sender<usize>],
    mut decide: impl FnMut(&[Ask]) -> Result<Vec<usize>>,
) -> Result<Vec<EpisodeResult>> {
    let mut results: Vec<Option<EpisodeResult>> = vec![None; replies.len()];
    let mut live = replies.len();
    while live > 0 {
        let asks = next_round(rx, &mut results, &mut live)?;
        if asks.is_empty() {
            continue;
        }
        let actions = decide(&asks)?;
        for (a, &t) in asks.iter().zip(&actions) {
            replies[a.idx].send(t).map_err(|_| Error::Model {
                message: format!("episode {} stopped waiting", a.idx),
            })?;
        }
    }
    results
        .into_iter()
        .map(|r| {
            r.ok_or_else(|| Error::Model {
                message: "an episode has no result".into(),
            })
        })
        .collect()
}

/// One round: a message from each of the `live` episodes, either its next request or its end
/// (its result goes into `results`, and `live` counts it off). Returns the requests sorted by
/// slot.
fn next_round(
    rx: &Receiver<Event>,
    results: &mut [Option<EpisodeResult>],
    live: &mut usize,
) -> Result<Vec<Ask>> {
    let expected = *live;
    let mut asks = Vec::with_capacity(expected);
    for _ in 0..expected {
        match rx.recv() {
            Ok(Event::Ask(a)) => asks.push(a),
            Ok(Event::Done(i, r)) => {
                results[i] = Some(r?);
                *live -= 1;
            }
            Err(_) => {
                return Err(Error::Model {
                    message: "an episode thread ended without reporting".into(),
                })
            }
        }
    }
    asks.sort_by_key(|a| a.idx);
    Ok(asks)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::Inputs;
    use marvin_core::env::graph::synthetic;
    use marvin_core::traffic::Congestion;
    use std::time::Duration;

    /// Two teacher-forced episodes on a small synthetic graph, the second one's first tour
    /// being `bad`; the rollout's outcome as text, or `None` if it has not ended after a minute.
    fn rollout_with(bad: Vec<usize>) -> Option<std::result::Result<usize, String>> {
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            let g = synthetic(8, 1);
            let slot = |tours: Vec<Vec<usize>>| Slot {
                graph: &g,
                setup: EpisodeSetup {
                    starts: vec![0, 4],
                    passes: vec![1; g.n],
                    congestion: Congestion::free_flow(g.n),
                },
                teacher: Teacher::Tours(tours),
                objective: Objective::FleetHours,
            };
            let slots = vec![
                slot(vec![(0..g.n).collect(), Vec::new()]),
                slot(vec![bad, (0..g.n).collect()]),
            ];
            let r = rollout(&slots, false, Inputs::Home.features(), |asks: &[Ask]| {
                Ok(asks.iter().map(|a| a.target.unwrap_or(0)).collect())
            });
            let _ = tx.send(r.map(|done| done.len()).map_err(|e| e.to_string()));
        });
        rx.recv_timeout(Duration::from_secs(60)).ok()
    }

    #[test]
    fn a_panicking_episode_ends_the_rollout_with_an_error() {
        // The same batch with good tours runs to the end...
        assert_eq!(rollout_with(vec![1, 2]), Some(Ok(2)));
        // ...and with a segment the graph does not have, the second episode's thread panics on
        // the index: the rollout ends with that as its error instead of waiting for ever.
        let e = rollout_with(vec![107])
            .expect("the rollout ended")
            .expect_err("the bad episode fails");
        assert!(
            e.contains("episode 1 of the batch failed") && e.contains("index out of bounds"),
            "{e}"
        );
    }
}
