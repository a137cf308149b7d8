//! The log's seeks, built as the decisions stream by in time order ([`Seeker`]): per vehicle it holds the
//! seek being built and the one decision whose successor is not yet known, and of the outcomes (read along
//! in time order) those whose decision may still come, never the log.
use std::cmp::Reverse;
use std::collections::{BinaryHeap, HashMap};

use anyhow::Result;

use super::read::{LoggedDecision, LoggedOutcome, Outcomes};
use super::{LogCounts, MAX_GAP_MS};
use cac_core::action::{Action, NUM_ACTIONS};
use cac_core::city::{Cell, City, TimeSlot};
use cac_core::decision_log::JOIN_WINDOW_MS;
use cac_core::mdp;
use cac_core::tables::state_index;

/// A logged decision as a seek keeps it for off-policy evaluation: its state, the told move and the
/// distribution that was served.
#[derive(Debug, Clone, Copy)]
pub struct SeekDecision {
    pub cell: u32,
    pub slot: u32,
    pub day: u32,
    pub action: u32,
    pub probs: Option<[f32; NUM_ACTIONS]>,
}

/// One logged seek: its transitions `(state, action, reward, next state, done)`.
pub(super) struct Seek {
    pub steps: Vec<(u32, u8, f32, u32, f32)>,
    /// The logged decisions the steps come from (a pickup's PICKUP step after a move comes from none); kept
    /// only when the seeker is asked to.
    pub decisions: Vec<SeekDecision>,
    pub start_ms: i64,
    pub end_ms: i64,
    pub success: bool,
    pub fare: f32,
    /// The vehicle's place in the sorted list of vehicles ([`Seeker::finish`]).
    pub vehicle: usize,
    /// Creation order, which within a vehicle is time order.
    order: u64,
}

/// A vehicle's open state: its seek being built and its newest decision, waiting for the next.
#[derive(Default)]
struct Open {
    seek: Option<Seek>,
    pending: Option<LoggedDecision>,
}

fn state_of(city: &City, d: &LoggedDecision) -> Result<(Cell, TimeSlot)> {
    anyhow::ensure!(
        d.cell < city.num_cells() && d.slot < 288 && d.day < 7 && (d.action as usize) < NUM_ACTIONS,
        "decision {}/{} is not a state of the base data set's city {} (cell {}, slot {}, day {}, action {})",
        d.request_id,
        d.state_index,
        city.name,
        d.cell,
        d.slot,
        d.day,
        d.action
    );
    Ok((
        city.cell_of_id(d.cell),
        TimeSlot {
            slot: d.slot,
            day: d.day,
        },
    ))
}

/// Builds the log's seeks by the rules of the module above, one decision at a time.
pub(super) struct Seeker<'c> {
    city: &'c City,
    alpha: f64,
    keep_decisions: bool,
    /// The outcomes not yet read, in time order.
    outcomes: std::iter::Peekable<Outcomes>,
    /// Outcomes read whose decision may still come, by that decision.
    ending: HashMap<(String, u32), LoggedOutcome>,
    /// `ending`'s keys by the time after which their decision cannot come.
    expiry: BinaryHeap<Reverse<(i64, String, u32)>>,
    last_outcome_ms: i64,
    vehicles: HashMap<String, (usize, Open, i64)>,
    names: Vec<String>,
    done: Vec<Seek>,
    counts: LogCounts,
    order: u64,
    /// At most this many seeks kept, a uniform sample of those closed (reservoir sampling); `None`: all.
    sample: Option<(usize, rand_chacha::ChaCha8Rng)>,
    /// Instead of keeping them: each seek handed on as it closes ([`Seeker::streaming`]).
    sink: Option<SeekSink<'c>>,
    closed: u64,
}

type SeekSink<'c> = Box<dyn FnMut(Seek) -> Result<()> + 'c>;

impl<'c> Seeker<'c> {
    /// `outcomes` in time order (as an export writes them).
    pub fn new(city: &'c City, alpha: f64, outcomes: Outcomes, keep_decisions: bool) -> Seeker<'c> {
        Seeker {
            city,
            alpha,
            keep_decisions,
            outcomes: outcomes.peekable(),
            ending: HashMap::new(),
            expiry: BinaryHeap::new(),
            last_outcome_ms: i64::MIN,
            counts: LogCounts::default(),
            vehicles: HashMap::new(),
            names: Vec::new(),
            done: Vec::new(),
            order: 0,
            sample: None,
            sink: None,
            closed: 0,
        }
    }

    /// Hands every seek to `each` as it closes (in the order seeks close) instead of keeping it, so memory
    /// holds only the open seeks and the join's window whatever the log's length.
    pub fn streaming(mut self, each: impl FnMut(Seek) -> Result<()> + 'c) -> Self {
        self.sink = Some(Box::new(each));
        self
    }

    /// Keeps a uniform sample of at most `n` seeks (seeded), so memory stays bounded by `n` and the number
    /// of vehicles, not by the log.
    pub fn sampled(mut self, n: usize, seed: u64) -> Self {
        use rand::SeedableRng;
        self.sample = Some((n, rand_chacha::ChaCha8Rng::seed_from_u64(seed)));
        self
    }

    /// Reads the outcomes that may end a decision made at `t_ms` (an outcome's decision is at most the join's
    /// window before it), and forgets those whose decision was before `t_ms` and did not come (`None`: reads
    /// the rest, to count them).
    fn read_outcomes_for(&mut self, t_ms: Option<i64>) -> Result<()> {
        let horizon = t_ms.map_or(i64::MAX, |t| t.saturating_add(JOIN_WINDOW_MS));
        while self
            .outcomes
            .peek()
            .is_some_and(|o| o.as_ref().map_or(true, |o| o.occurred_at_ms <= horizon))
        {
            let o = self.outcomes.next().expect("peeked")?;
            anyhow::ensure!(
                o.occurred_at_ms >= self.last_outcome_ms,
                "the outcomes are not in time order (an outcome of {} at {} ms after one at {} ms)",
                o.vehicle_id,
                o.occurred_at_ms,
                self.last_outcome_ms
            );
            self.last_outcome_ms = o.occurred_at_ms;
            self.counts.outcomes += 1;
            match (o.decision_request_id.clone(), o.decision_state_index) {
                (Some(r), Some(i)) if t_ms.is_some() => {
                    let until = o.decision_at_ms.unwrap_or(o.occurred_at_ms);
                    self.expiry.push(Reverse((until, r.clone(), i)));
                    self.ending.insert((r, i), o);
                }
                (Some(_), Some(_)) => {}
                _ => self.counts.unjoined_outcomes += 1,
            }
        }
        while let Some(Reverse((until, ..))) = self.expiry.peek() {
            if t_ms.is_some_and(|t| *until >= t) {
                break;
            }
            let Reverse((_, r, i)) = self.expiry.pop().expect("peeked");
            self.ending.remove(&(r, i));
        }
        Ok(())
    }

    /// The next decision of the log; a vehicle's decisions must come in time order.
    pub fn see(&mut self, d: LoggedDecision) -> Result<()> {
        self.counts.decisions += 1;
        self.read_outcomes_for(Some(d.decided_at_ms))?;
        let Some(name) = d.vehicle_id.clone() else {
            self.counts.without_vehicle += 1;
            return Ok(());
        };
        if !self.vehicles.contains_key(&name) {
            self.names.push(name.clone());
            let v = self.names.len() - 1;
            self.vehicles
                .insert(name.clone(), (v, Open::default(), i64::MIN));
        }
        let (vehicle, mut open, last_ms) = self.vehicles.remove(&name).expect("inserted");
        anyhow::ensure!(
            d.decided_at_ms >= last_ms,
            "the log is not in time order: vehicle {name}'s decision {}/{} comes after a later one",
            d.request_id,
            d.state_index
        );
        let at = d.decided_at_ms;
        if let Some(p) = open.pending.take() {
            self.resolve(&mut open, p, Some(&d))?;
        }
        self.start(&mut open, &d, vehicle)?;
        self.vehicles.insert(name, (vehicle, open, at));
        Ok(())
    }

    /// A decision that arrives: it opens a seek if none is open, and either ends it (an outcome joined to
    /// it) or waits for the vehicle's next decision.
    fn start(&mut self, open: &mut Open, d: &LoggedDecision, vehicle: usize) -> Result<()> {
        let city = self.city;
        let (cell, t) = state_of(city, d)?;
        let s = state_index(city, &cell, t);
        let led = mdp::transition(city, cell, t, Action::ALL[d.action as usize]);
        let order = &mut self.order;
        let current = open.seek.get_or_insert_with(|| {
            *order += 1;
            Seek {
                steps: Vec::new(),
                decisions: Vec::new(),
                start_ms: d.decided_at_ms,
                end_ms: d.decided_at_ms,
                success: false,
                fare: 0.0,
                vehicle,
                order: *order,
            }
        });
        let Some(o) = self.ending.get(&(d.request_id.clone(), d.state_index)) else {
            open.pending = Some(d.clone());
            return Ok(());
        };
        let penalty = mdp::reward(None, self.alpha);
        current.end_ms = o.occurred_at_ms.max(d.decided_at_ms);
        let before = current.steps.len();
        if o.kind == "pickup" {
            let fare = o.fare.unwrap_or(0.0);
            let alpha = self.alpha;
            let pickup = |at: u32| {
                (
                    at,
                    Action::Pickup.index() as u8,
                    mdp::reward(Some(fare), alpha),
                    at,
                    1.0,
                )
            };
            match (o.cell, led) {
                (Some(c), _) if c == d.cell => current.steps.push(pickup(s)),
                (Some(c), Some((to, t2))) if c == city.cell_id(to) => {
                    let s2 = state_index(city, &to, t2);
                    current.steps.push((s, d.action as u8, penalty, s2, 0.0));
                    current.steps.push(pickup(s2));
                }
                _ => self.counts.pickups_elsewhere += 1,
            }
            if current.steps.last().is_some_and(|st| st.4 == 1.0) {
                current.success = true;
                current.fare = fare as f32;
            }
        } else if let Some((to, t2)) = led {
            current
                .steps
                .push((s, d.action as u8, penalty, state_index(city, &to, t2), 0.0));
        }
        if current.steps.len() > before && self.keep_decisions {
            current.decisions.push(compact(d));
        }
        self.close(open)
    }

    /// A waiting decision `d` once the vehicle's next decision (or the end of the log) is known: the next
    /// decision says where the move led, if the vehicle followed it.
    fn resolve(
        &mut self,
        open: &mut Open,
        d: LoggedDecision,
        next: Option<&LoggedDecision>,
    ) -> Result<()> {
        let city = self.city;
        let (cell, t) = state_of(city, &d)?;
        let led = mdp::transition(city, cell, t, Action::ALL[d.action as usize]);
        let next = next.filter(|n| n.decided_at_ms - d.decided_at_ms <= MAX_GAP_MS);
        let followed = match (next, led) {
            (Some(n), Some((to, _))) => n.cell == city.cell_id(to),
            _ => false,
        };
        if !followed {
            if next.is_some() {
                self.counts.not_followed += 1;
            }
            return self.close(open);
        }
        let n = next.expect("followed");
        let (nc, nt) = state_of(city, n)?;
        let penalty = mdp::reward(None, self.alpha);
        let current = open.seek.as_mut().expect("a waiting decision has its seek");
        current.steps.push((
            state_index(city, &cell, t),
            d.action as u8,
            penalty,
            state_index(city, &nc, nt),
            0.0,
        ));
        if self.keep_decisions {
            current.decisions.push(compact(&d));
        }
        current.end_ms = n.decided_at_ms;
        Ok(())
    }

    fn close(&mut self, open: &mut Open) -> Result<()> {
        let Some(s) = open.seek.take().filter(|s| !s.steps.is_empty()) else {
            return Ok(());
        };
        self.closed += 1;
        if let Some(each) = &mut self.sink {
            return each(s);
        }
        match &mut self.sample {
            Some((n, _)) if self.done.len() < *n => self.done.push(s),
            Some((_, rng)) => {
                // Algorithm R: the k-th seek replaces a kept one with probability n / k.
                let at = rand::Rng::random_range(rng, 0..self.closed) as usize;
                if let Some(slot) = self.done.get_mut(at) {
                    *slot = s;
                }
            }
            None => self.done.push(s),
        }
        Ok(())
    }

    /// The seeks (or the sample kept), vehicle by vehicle in the order of their names and each vehicle's in
    /// time order, the sorted vehicle names, and the counts (`trajectories`: every seek the log has).
    pub fn finish(mut self) -> Result<(Vec<Seek>, Vec<String>, LogCounts)> {
        self.read_outcomes_for(None)?;
        let mut open: Vec<(usize, Open)> = std::mem::take(&mut self.vehicles)
            .into_values()
            .map(|(v, o, _)| (v, o))
            .collect();
        // In the order vehicles first appeared, not the map's: a sample must not depend on hashing.
        open.sort_by_key(|(v, _)| *v);
        for (_, mut o) in open {
            if let Some(p) = o.pending.take() {
                self.resolve(&mut o, p, None)?;
            }
            self.close(&mut o)?;
        }
        let mut rank: Vec<usize> = (0..self.names.len()).collect();
        rank.sort_by(|&a, &b| self.names[a].cmp(&self.names[b]));
        let mut place = vec![0; rank.len()];
        for (p, &v) in rank.iter().enumerate() {
            place[v] = p;
        }
        for s in &mut self.done {
            s.vehicle = place[s.vehicle];
        }
        self.done.sort_by_key(|s| (s.vehicle, s.order));
        self.counts.seeks = self.closed;
        let names = rank.into_iter().map(|v| self.names[v].clone()).collect();
        Ok((self.done, names, self.counts))
    }
}

fn compact(d: &LoggedDecision) -> SeekDecision {
    SeekDecision {
        cell: d.cell,
        slot: d.slot,
        day: d.day,
        action: d.action,
        probs: d.probs,
    }
}
