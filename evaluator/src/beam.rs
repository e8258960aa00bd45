//! Beam search (`evaluator run --beam K`): the state-factored search of Speaker-Follower
//! as the released code runs it (`_dijkstra`, "called beam search to be consistent with
//! existing work"), with the speaker's rescoring.
//!
//! A hypothesis is a move: (the viewpoint it leaves, the action taken there), with the
//! decoder state after it and the sum of the follower's log-probabilities along its
//! route. Each round pops, per instruction, the unexpanded hypothesis of highest score
//! (one per state: a better route to a state replaces a worse one before it is popped),
//! walks the agent there, and expands it with one batched decoder step. A popped stop
//! hypothesis is a finished route; the search ends with `K` of them, when nothing is left
//! to pop, or after [`MAX_ROUNDS`] rounds. The finished routes are then ranked by
//! `w · mean log P_S(instruction | route) + (1 − w) · mean log P_F(route | instruction)`
//! (per word and per step, as the released code averages both) and the best is the answer.
//!
//! What the leaderboard counts is every viewpoint the agent physically visited: the walk
//! between the popped hypotheses along edges it has seen, back to the start, then the
//! chosen route. So the trajectory in the result file is that whole walk: path length
//! grows and SPL falls, as the paper's "Beam Search" row (Table 3) shows.

use std::collections::{HashMap, HashSet};

use model::batch::{Featurizer, pad_tokens};
use model::follower::{Context, DecoderState};
use model::speaker::{RouteWalk, Speaker};
use sim::dataset::Split;
use sim::env::{BatchEnv, EnvConfig, EpisodeStart};
use sim::metrics::ResultEntry;
use sim::{ViewIndex, World};
use tch::{Device, Kind, Tensor};

/// Rounds of the search at most (the released code's bound).
pub const MAX_ROUNDS: usize = 300;
/// The Navigator's beam width when a request asks for beam search without one.
pub const DEFAULT_WIDTH: usize = 5;
/// The widest beam the Navigator searches.
pub const MAX_WIDTH: u32 = 32;
/// The action of the start hypothesis.
const START: i32 = -95;
/// The action of a stop hypothesis.
const STOP: i32 = -1;

/// The speaker that rescores finished routes, with its features and weight `w`.
#[derive(Debug)]
pub struct Rescorer<'a> {
    pub speaker: &'a Speaker,
    pub featurizer: &'a Featurizer,
    pub weight: f64,
}

#[derive(Debug)]
struct Hypothesis {
    /// (viewpoint left, action): the state's identity.
    key: (u32, i32),
    /// Where the agent is after the move, and where it looks.
    at: u32,
    view: ViewIndex,
    /// The decoder state after the move (rows of one batch; none for stop).
    state: Option<DecoderState>,
    from: Option<usize>,
    score: f64,
    /// The follower's log-probability of each action along the route.
    steps: Vec<f64>,
    popped: bool,
}

/// One instruction's search.
#[derive(Debug)]
struct Search {
    scan: u32,
    start: u32,
    hypotheses: Vec<Hypothesis>,
    index: HashMap<(u32, i32), usize>,
    finished: Vec<usize>,
    ended: bool,
    /// Every viewpoint the agent has stood on, in order.
    walked: Vec<u32>,
    /// Edges the agent has seen (from the viewpoints it has stood on), both ways.
    known: HashMap<u32, Vec<(u32, f64)>>,
    explored: HashSet<u32>,
}

impl Search {
    /// The best hypothesis not yet popped (the earliest of equals).
    fn best(&self) -> Option<usize> {
        let mut best: Option<usize> = None;
        for (k, h) in self.hypotheses.iter().enumerate() {
            if !h.popped && best.is_none_or(|b| h.score > self.hypotheses[b].score) {
                best = Some(k);
            }
        }
        best
    }

    /// Walks the agent to `to` along the shortest path over the edges it has seen.
    fn walk_to(&mut self, to: u32) {
        let from = *self.walked.last().expect("the start");
        if from == to {
            return;
        }
        let path = shortest_path(&self.known, from, to)
            .expect("a popped hypothesis lies one seen edge beyond a viewpoint the agent stood on");
        self.walked.extend(path.into_iter().skip(1));
    }

    fn explore(&mut self, world: &World, at: u32) {
        if !self.explored.insert(at) {
            return;
        }
        for c in world.candidates(self.scan, at) {
            self.known.entry(at).or_default().push((c.to, c.distance));
            self.known.entry(c.to).or_default().push((at, c.distance));
        }
    }

    /// The route of hypothesis `h`: each state's (viewpoint, view), from the start.
    fn route(&self, mut h: usize) -> Vec<(u32, ViewIndex)> {
        let mut out = Vec::new();
        loop {
            let hyp = &self.hypotheses[h];
            out.push((hyp.at, hyp.view));
            match hyp.from {
                Some(f) => h = f,
                None => break,
            }
        }
        out.reverse();
        out
    }
}

/// Dijkstra over a small adjacency map; the path from `from` to `to`, both included (the
/// walk between two popped hypotheses goes over the edges seen so far).
pub fn shortest_path(graph: &HashMap<u32, Vec<(u32, f64)>>, from: u32, to: u32) -> Option<Vec<u32>> {
    let mut dist: HashMap<u32, f64> = HashMap::from([(from, 0.0)]);
    let mut previous: HashMap<u32, u32> = HashMap::new();
    let mut done: HashSet<u32> = HashSet::new();
    loop {
        let (&u, &d) = dist
            .iter()
            .filter(|(v, _)| !done.contains(*v))
            .min_by(|a, b| a.1.total_cmp(b.1).then(a.0.cmp(b.0)))?;
        if u == to {
            break;
        }
        done.insert(u);
        for &(v, w) in graph.get(&u).map(Vec::as_slice).unwrap_or(&[]) {
            if d + w < *dist.get(&v).unwrap_or(&f64::INFINITY) {
                dist.insert(v, d + w);
                previous.insert(v, u);
            }
        }
    }
    let mut path = vec![to];
    while let Some(&p) = previous.get(path.last().expect("non-empty")) {
        path.push(p);
    }
    path.reverse();
    Some(path)
}

/// Runs the search for every episode of `split`, `batch` at a time; one result entry
/// per episode, in order.
pub fn evaluate(
    policy: actor::Policy<'_>,
    world: &World,
    split: &Split,
    batch: usize,
    k: usize,
    rescorer: Option<&Rescorer<'_>>,
) -> Vec<ResultEntry> {
    let mut out = Vec::with_capacity(split.episodes.len());
    let mut env = BatchEnv::new(world, EnvConfig::default());
    for chunk in split.episodes.chunks(batch.max(1)) {
        let inputs: Vec<actor::EpisodeInput> = chunk
            .iter()
            .map(|e| actor::EpisodeInput::new(e, policy.vocab))
            .collect();
        out.extend(search(policy, world, &mut env, &inputs, k, rescorer));
    }
    out
}

fn rows(index: &[usize], device: Device) -> Tensor {
    Tensor::from_slice(&index.iter().map(|&i| i as i64).collect::<Vec<_>>()).to_device(device)
}

/// The search for `episodes` at once (one batched decoder step per round); one result
/// entry per episode (its id the episode's), in order.
pub fn search(
    policy: actor::Policy<'_>,
    world: &World,
    env: &mut BatchEnv,
    episodes: &[actor::EpisodeInput],
    k: usize,
    rescorer: Option<&Rescorer<'_>>,
) -> Vec<ResultEntry> {
    let _no_grad = tch::no_grad_guard();
    let k = k.max(1);
    let device = policy.device();
    let tokens: Vec<&[i64]> = episodes.iter().map(|e| e.tokens.as_slice()).collect();
    let (tokens, lengths) = pad_tokens(&tokens, device);
    let (context, state) = policy.follower.encode(&tokens, &lengths, None);
    let mut searches: Vec<Search> = episodes
        .iter()
        .enumerate()
        .map(|(i, e)| {
            let start = Hypothesis {
                key: (e.start.start, START),
                at: e.start.start,
                view: ViewIndex::start(e.start.heading),
                state: Some(state.select(&rows(&[i], device))),
                from: None,
                score: 0.0,
                steps: Vec::new(),
                popped: false,
            };
            Search {
                scan: e.start.scan,
                start: e.start.start,
                index: HashMap::from([(start.key, 0)]),
                hypotheses: vec![start],
                finished: Vec::new(),
                ended: false,
                walked: vec![e.start.start],
                known: HashMap::new(),
                explored: HashSet::new(),
            }
        })
        .collect();
    for _ in 0..MAX_ROUNDS {
        // Pop one hypothesis per running search; stops finish routes, moves expand.
        let mut expand: Vec<(usize, usize)> = Vec::new();
        for (i, s) in searches.iter_mut().enumerate() {
            if s.ended {
                continue;
            }
            let Some(h) = s.best() else {
                s.ended = true;
                continue;
            };
            s.hypotheses[h].popped = true;
            let at = s.hypotheses[h].at;
            s.walk_to(at);
            if s.hypotheses[h].key.1 == STOP {
                s.finished.push(h);
                s.ended = s.finished.len() >= k;
            } else {
                s.explore(world, at);
                expand.push((i, h));
            }
        }
        if expand.is_empty() {
            if searches.iter().all(|s| s.ended) {
                break;
            }
            continue;
        }
        // One batched decoder step from every popped move.
        env.reset(std::iter::empty::<EpisodeStart>())
            .expect("an empty batch");
        for &(i, h) in &expand {
            let s = &searches[i];
            let hyp = &s.hypotheses[h];
            let start = EpisodeStart {
                scan: s.scan,
                start: hyp.at,
                goal: hyp.at,
                heading: 0.0,
            };
            env.join_view(start, hyp.view).expect("a viewpoint of the scan");
        }
        let which: Vec<usize> = expand.iter().map(|&(i, _)| i).collect();
        let states: Vec<&DecoderState> = expand
            .iter()
            .map(|&(i, h)| searches[i].hypotheses[h].state.as_ref().expect("a move"))
            .collect();
        let stacked = DecoderState::cat(&states);
        let ctx: Context = context.select(&rows(&which, device));
        let alive: Vec<usize> = (0..expand.len()).collect();
        let (input, _) = policy
            .featurizer
            .step_input(env, &alive, &mut model::batch::NoiseState::clean());
        let (next, logits) = policy.follower.step(&ctx, &stacked, &input, None);
        let width = logits.size()[1] as usize;
        let log_probs = Vec::<f32>::try_from(
            logits
                .log_softmax(1, Kind::Float)
                .to_device(Device::Cpu)
                .view([-1]),
        )
        .expect("log-probabilities");
        for (slot, &(i, h)) in expand.iter().enumerate() {
            let after = next.select(&rows(&[slot], device));
            let s = &mut searches[i];
            let (at, view, score, steps) = {
                let hyp = &s.hypotheses[h];
                (hyp.at, hyp.view, hyp.score, hyp.steps.clone())
            };
            let candidates = world.candidates(s.scan, at);
            for j in 0..=candidates.len() {
                let lp = f64::from(log_probs[slot * width + j]);
                let (key, to, to_view, state) = match candidates.get(j) {
                    Some(c) => (
                        (at, j as i32),
                        c.to,
                        c.view,
                        Some(after.select(&rows(&[0], device))),
                    ),
                    None => ((at, STOP), at, view, None),
                };
                let mut route_steps = steps.clone();
                route_steps.push(lp);
                let hypothesis = Hypothesis {
                    key,
                    at: to,
                    view: to_view,
                    state,
                    from: Some(h),
                    score: score + lp,
                    steps: route_steps,
                    popped: false,
                };
                match s.index.get(&key) {
                    None => {
                        s.index.insert(key, s.hypotheses.len());
                        s.hypotheses.push(hypothesis);
                    }
                    Some(&e) if !s.hypotheses[e].popped && hypothesis.score > s.hypotheses[e].score => {
                        s.hypotheses[e] = hypothesis;
                    }
                    Some(_) => {}
                }
            }
        }
    }
    searches
        .into_iter()
        .zip(episodes)
        .map(|(mut s, e)| {
            let chosen = choose(&s, &e.tokens, world, rescorer, e.start.heading);
            let back = s.start;
            s.walk_to(back);
            let scan = world.scan(s.scan);
            let mut trajectory: Vec<(String, f64, f64)> = s
                .walked
                .iter()
                .map(|&v| (scan.viewpoint_id(v).to_owned(), 0.0, 0.0))
                .collect();
            trajectory.extend(
                chosen
                    .into_iter()
                    .map(|(v, view)| (scan.viewpoint_id(v).to_owned(), view.heading(), view.elevation())),
            );
            ResultEntry {
                instr_id: e.instr_id.clone(),
                trajectory,
            }
        })
        .collect()
}

/// The finished route of highest combined score (without any finished route, the best
/// popped move's).
fn choose(
    s: &Search,
    tokens: &[i64],
    world: &World,
    rescorer: Option<&Rescorer<'_>>,
    heading: f64,
) -> Vec<(u32, ViewIndex)> {
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
    if s.finished.is_empty() {
        let best = (0..s.hypotheses.len())
            .filter(|&h| s.hypotheses[h].popped)
            .max_by(|&a, &b| s.hypotheses[a].score.total_cmp(&s.hypotheses[b].score))
            .unwrap_or(0);
        return s.route(best);
    }
    let routes: Vec<Vec<(u32, ViewIndex)>> = s.finished.iter().map(|&h| s.route(h)).collect();
    let listener: Vec<f64> = s.finished.iter().map(|&h| mean(&s.hypotheses[h].steps)).collect();
    let speaker: Vec<f64> = match rescorer {
        Some(r) if r.weight > 0.0 => {
            let walks: Vec<RouteWalk> = routes
                .iter()
                .map(|route| {
                    let mut path: Vec<u32> = route.iter().map(|&(v, _)| v).collect();
                    path.dedup(); // the stop state stands where the last move arrived
                    RouteWalk {
                        scan: s.scan,
                        path,
                        heading,
                    }
                })
                .collect();
            let input = r
                .featurizer
                .route_input(world, &walks, &mut model::batch::NoiseState::clean())
                .expect("a searched route is a walk");
            let context = r.speaker.encode(&input, None);
            let repeated: Vec<&[i64]> = walks.iter().map(|_| tokens).collect();
            let (tokens, _) = pad_tokens(&repeated, r.featurizer.device());
            r.speaker.mean_log_probs(&context, &tokens)
        }
        _ => vec![0.0; routes.len()],
    };
    let w = rescorer.map_or(0.0, |r| r.weight);
    let score = |k: usize| w * speaker[k] + (1.0 - w) * listener[k];
    let best = (0..routes.len())
        .max_by(|&a, &b| score(a).total_cmp(&score(b)).then(b.cmp(&a)))
        .expect("finished routes");
    routes.into_iter().nth(best).expect("in range")
}
