//! The event script: `--event T:KIND[:ARG]`, T seconds after the first engagement.

use std::fmt;
use std::str::FromStr;

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum EventKind {
    /// The pilot switches to the hold mode, and back after this many seconds (None: for good).
    ModeAway(Option<f64>),
    /// The link goes silent both ways for this many seconds.
    Drop(f64),
    /// Bad input of every kind the executor must survive.
    Garbage,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Event {
    pub at_s: f64,
    pub kind: EventKind,
}

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("--event {text:?}: {reason}")]
pub struct EventError {
    pub text: String,
    pub reason: String,
}

fn seconds(text: &str, what: &str, value: &str) -> Result<f64, EventError> {
    let err = |reason: String| EventError {
        text: text.to_string(),
        reason,
    };
    let v: f64 = value
        .parse()
        .map_err(|_| err(format!("{what} {value:?} is not a number")))?;
    if !(v.is_finite() && v >= 0.0) {
        return Err(err(format!("{what} {value} must be finite and >= 0")));
    }
    Ok(v)
}

impl FromStr for Event {
    type Err = EventError;

    fn from_str(text: &str) -> Result<Self, Self::Err> {
        let err = |reason: &str| EventError {
            text: text.to_string(),
            reason: reason.to_string(),
        };
        let mut parts = text.split(':');
        let at = parts.next().unwrap_or_default();
        let Some(kind) = parts.next() else {
            return Err(err(
                "expected T:KIND[:ARG] (KIND: mode-away, drop, garbage)",
            ));
        };
        let arg = parts.next();
        if parts.next().is_some() {
            return Err(err("too many ':' fields; expected T:KIND[:ARG]"));
        }
        let at_s = seconds(text, "time", at)?;
        let kind = match (kind, arg) {
            ("mode-away", None) => EventKind::ModeAway(None),
            ("mode-away", Some(d)) => EventKind::ModeAway(Some(seconds(text, "duration", d)?)),
            ("drop", Some(d)) => EventKind::Drop(seconds(text, "duration", d)?),
            ("drop", None) => return Err(err("drop needs a duration: T:drop:D")),
            ("garbage", None) => EventKind::Garbage,
            ("garbage", Some(_)) => return Err(err("garbage takes no argument")),
            (other, _) => {
                return Err(EventError {
                    text: text.to_string(),
                    reason: format!("unknown kind {other:?} (expected mode-away, drop or garbage)"),
                });
            }
        };
        Ok(Event { at_s, kind })
    }
}

impl fmt::Display for Event {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.kind {
            EventKind::ModeAway(None) => write!(f, "{}:mode-away", self.at_s),
            EventKind::ModeAway(Some(d)) => write!(f, "{}:mode-away:{d}", self.at_s),
            EventKind::Drop(d) => write!(f, "{}:drop:{d}", self.at_s),
            EventKind::Garbage => write!(f, "{}:garbage", self.at_s),
        }
    }
}

/// What the simulator does at one instant of the script.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Action {
    /// The pilot's switch: true to the commanded mode, false to the hold mode.
    PilotSwitch(bool),
    DropFor(f64),
    Garbage,
}

/// The script as actions in time order, handed out as their time comes.
#[derive(Debug, Clone, Default)]
pub struct Schedule {
    /// (seconds after engagement, action), sorted; `next` is the first not yet handed out.
    actions: Vec<(f64, Action)>,
    next: usize,
}

impl Schedule {
    pub fn new(events: &[Event]) -> Self {
        let mut actions = Vec::new();
        for e in events {
            match e.kind {
                EventKind::ModeAway(back) => {
                    actions.push((e.at_s, Action::PilotSwitch(false)));
                    if let Some(d) = back {
                        actions.push((e.at_s + d, Action::PilotSwitch(true)));
                    }
                }
                EventKind::Drop(d) => actions.push((e.at_s, Action::DropFor(d))),
                EventKind::Garbage => actions.push((e.at_s, Action::Garbage)),
            }
        }
        // Stable: actions of one instant keep the order they were given in.
        actions.sort_by(|a, b| a.0.total_cmp(&b.0));
        Self { actions, next: 0 }
    }

    /// The actions due at `since_engaged_s` seconds after the first engagement.
    pub fn due(&mut self, since_engaged_s: f64) -> Vec<Action> {
        let start = self.next;
        while self
            .actions
            .get(self.next)
            .is_some_and(|(t, _)| *t <= since_engaged_s)
        {
            self.next += 1;
        }
        self.actions[start..self.next]
            .iter()
            .map(|(_, a)| *a)
            .collect()
    }

    pub fn is_empty(&self) -> bool {
        self.next >= self.actions.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_every_kind_and_round_trips() {
        for (text, kind) in [
            ("5:mode-away:2.5", EventKind::ModeAway(Some(2.5))),
            ("5:mode-away", EventKind::ModeAway(None)),
            ("0.5:drop:4", EventKind::Drop(4.0)),
            ("12:garbage", EventKind::Garbage),
        ] {
            let e: Event = text.parse().unwrap();
            assert_eq!(e.kind, kind, "{text}");
            let again: Event = e.to_string().parse().unwrap();
            assert_eq!(again, e);
        }
        assert_eq!("0.5:drop:4".parse::<Event>().unwrap().at_s, 0.5);
    }

    #[test]
    fn errors_name_the_text_and_the_problem() {
        for (text, needle) in [
            ("5", "expected T:KIND"),
            ("x:drop:1", "time \"x\""),
            ("-1:garbage", "must be finite and >= 0"),
            ("1:drop", "needs a duration"),
            ("1:drop:nan", "must be finite"),
            ("1:garbage:3", "no argument"),
            ("1:teleport", "unknown kind \"teleport\""),
            ("1:drop:1:2", "too many"),
            ("1:mode-away:inf", "must be finite"),
        ] {
            let e = text.parse::<Event>().unwrap_err().to_string();
            assert!(e.contains(&format!("{text:?}")), "{e}");
            assert!(e.contains(needle), "{text}: {e}");
        }
    }

    #[test]
    fn schedule_hands_out_actions_in_time_order_once() {
        let events: Vec<Event> = ["4:garbage", "1:mode-away:2", "2:drop:1"]
            .iter()
            .map(|t| t.parse().unwrap())
            .collect();
        let mut s = Schedule::new(&events);
        assert!(s.due(0.5).is_empty());
        assert_eq!(s.due(1.0), vec![Action::PilotSwitch(false)]);
        assert_eq!(s.due(2.5), vec![Action::DropFor(1.0)]);
        assert_eq!(
            s.due(10.0),
            vec![Action::PilotSwitch(true), Action::Garbage]
        );
        assert!(s.due(20.0).is_empty());
        assert!(s.is_empty());
    }
}
