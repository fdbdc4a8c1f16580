//! Recording a supervised run: every cycle's state and telemetry sample, indexed by k, as
//! they arrive. Room for every cycle is allocated before the clock starts, so recording
//! does not allocate while the loop runs.

use iceoryx2::port::subscriber::Subscriber;
use tightloop::contract::{self, state_flags, StateSample, Telemetry};

pub struct Recorder {
    pub states: Vec<Option<StateSample>>,
    pub telemetry: Vec<Option<Telemetry>>,
    /// Samples whose k had already arrived.
    pub duplicates: u64,
    /// Samples whose k lies outside the run (a plant that runs longer than the run).
    pub out_of_range: u64,
    /// The state sample with the highest k so far.
    pub newest: Option<StateSample>,
    pub final_state: Option<StateSample>,
}

impl Recorder {
    /// Room for states k = 0 ..= cycles.
    pub fn new(cycles: u64) -> Self {
        let n = cycles as usize + 1;
        Self {
            states: vec![None; n],
            telemetry: vec![None; n],
            duplicates: 0,
            out_of_range: 0,
            newest: None,
            final_state: None,
        }
    }

    /// Takes everything buffered in the two subscribers.
    pub fn drain(
        &mut self,
        states: &Subscriber<contract::Ipc, StateSample, ()>,
        telemetry: &Subscriber<contract::Ipc, Telemetry, ()>,
    ) -> anyhow::Result<()> {
        while let Some(s) = states.receive()? {
            match self.states.get_mut(s.k as usize) {
                Some(slot) => {
                    self.duplicates += u64::from(slot.is_some());
                    *slot = Some(*s);
                    if self.newest.is_none_or(|n| s.k > n.k) {
                        self.newest = Some(*s);
                    }
                    if s.flags & state_flags::FINAL != 0 {
                        self.final_state = Some(*s);
                    }
                }
                // A k beyond the run is a contract violation, counted, never indexed.
                None => self.out_of_range += 1,
            }
        }
        while let Some(t) = telemetry.receive()? {
            match self.telemetry.get_mut(t.k as usize) {
                Some(slot) => {
                    self.duplicates += u64::from(slot.is_some());
                    *slot = Some(*t);
                }
                None => self.out_of_range += 1,
            }
        }
        Ok(())
    }

    /// The states up to the newest one recorded.
    pub fn recorded(&self) -> (&[Option<StateSample>], &[Option<Telemetry>]) {
        let n = self.newest.map_or(0, |s| (s.k as usize + 1).min(self.states.len()));
        (&self.states[..n], &self.telemetry[..n])
    }
}
