//! Link faults: packet loss, a one-way latency queue and silent windows (link drops), applied
//! to one direction of traffic. Pure over simulated time, so the loop owns the clock.

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::collections::VecDeque;

/// What a direction of the link did to the packets offered to it.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct FaultCounters {
    pub offered: u64,
    pub lost: u64,
    pub dropped: u64,
    pub delivered: u64,
}

#[derive(Debug, Clone)]
pub struct Faults<T> {
    loss: f64,
    latency_s: f64,
    rng: ChaCha8Rng,
    /// (due time, packet), in offer order; the latency is the same for all, so also due order.
    queue: VecDeque<(f64, T)>,
    /// Silent windows [start, end): nothing offered or coming due in one gets through.
    silent: Vec<(f64, f64)>,
    counters: FaultCounters,
}

impl<T> Faults<T> {
    /// `loss` in [0, 1] and `latency_s` >= 0 are checked by the caller (the CLI).
    pub fn new(loss: f64, latency_s: f64, seed: u64) -> Self {
        Self {
            loss,
            latency_s,
            rng: ChaCha8Rng::seed_from_u64(seed),
            queue: VecDeque::new(),
            silent: Vec::new(),
            counters: FaultCounters::default(),
        }
    }

    /// The link goes silent from `now` for `duration_s`.
    pub fn silence(&mut self, now: f64, duration_s: f64) {
        self.silent.retain(|&(_, end)| end > now);
        self.silent.push((now, now + duration_s));
    }

    pub fn is_silent(&self, now: f64) -> bool {
        self.silent.iter().any(|&(s, e)| now >= s && now < e)
    }

    pub fn counters(&self) -> FaultCounters {
        self.counters
    }

    pub fn offer(&mut self, now: f64, packet: T) {
        self.counters.offered += 1;
        if self.is_silent(now) {
            self.counters.dropped += 1;
            return;
        }
        if self.loss > 0.0 && self.rng.random::<f64>() < self.loss {
            self.counters.lost += 1;
            return;
        }
        self.queue.push_back((now + self.latency_s, packet));
    }

    /// The next packet due by `now`, if any.
    pub fn take_due(&mut self, now: f64) -> Option<T> {
        while self.queue.front().is_some_and(|(due, _)| *due <= now) {
            let (due, packet) = self.queue.pop_front()?;
            if self.is_silent(due) {
                self.counters.dropped += 1;
                continue;
            }
            self.counters.delivered += 1;
            return Some(packet);
        }
        None
    }

    /// When the oldest queued packet comes due (to bound the loop's sleep).
    pub fn next_due(&self) -> Option<f64> {
        self.queue.front().map(|(due, _)| *due)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn drain(f: &mut Faults<u32>, now: f64) -> Vec<u32> {
        std::iter::from_fn(|| f.take_due(now)).collect()
    }

    #[test]
    fn no_faults_delivers_everything_at_once_in_order() {
        let mut f = Faults::new(0.0, 0.0, 1);
        for i in 0..5 {
            f.offer(0.0, i);
        }
        assert_eq!(drain(&mut f, 0.0), vec![0, 1, 2, 3, 4]);
        assert_eq!(f.counters().delivered, 5);
    }

    #[test]
    fn latency_holds_packets_until_due() {
        let mut f = Faults::new(0.0, 0.1, 1);
        f.offer(0.0, 1);
        f.offer(0.05, 2);
        assert!(drain(&mut f, 0.09).is_empty());
        assert_eq!(f.next_due(), Some(0.1));
        assert_eq!(drain(&mut f, 0.1), vec![1]);
        assert_eq!(drain(&mut f, 0.2), vec![2]);
    }

    #[test]
    fn loss_drops_about_its_fraction() {
        let mut f = Faults::new(0.1, 0.0, 7);
        for i in 0..10_000 {
            f.offer(0.0, i);
        }
        let got = drain(&mut f, 0.0).len();
        assert!((8_700..=9_300).contains(&got), "{got} of 10000 delivered");
        assert_eq!(f.counters().lost as usize, 10_000 - got);
        let mut none = Faults::new(1.0, 0.0, 7);
        none.offer(0.0, 1);
        assert!(drain(&mut none, 1.0).is_empty());
    }

    #[test]
    fn a_silent_window_drops_both_new_and_in_flight_packets() {
        let mut f = Faults::new(0.0, 0.2, 1);
        f.offer(0.0, 1); // due at 0.2, inside the window
        f.silence(0.1, 1.0);
        f.offer(0.5, 2); // offered inside
        f.offer(1.2, 3); // offered after, due at 1.4
        assert!(f.is_silent(0.1) && f.is_silent(1.09) && !f.is_silent(1.1));
        assert_eq!(drain(&mut f, 2.0), vec![3]);
        assert_eq!(f.counters().dropped, 2);
    }
}
