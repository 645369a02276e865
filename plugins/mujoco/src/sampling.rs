//! robosuite's observation clock. robosuite does not read observations after
//! a control step: each observable keeps a timer, advanced by one model
//! timestep per physics substep (and per forced update), and samples its
//! sensor at the first substep of each sampling period (`Observable.update`
//! with delay 0). For LIBERO (20 Hz control, 25 substeps) that is one substep
//! before the end of a step, so `robot0_eef_pos` lags the simulator's state by
//! up to ~0.2 mm and images by as much. A policy trained on LIBERO's datasets
//! saw observations taken this way; the world reproduces the clock, in f64
//! exactly as robosuite's Python does, so it gives the same numbers.

/// The timer of robosuite's observables (all share LIBERO's sampling rate).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Clock {
    /// `1 / sampling_rate` (robosuite: `1. / control_freq`).
    pub period: f64,
    /// The model timestep added per update.
    pub timestep: f64,
    since_sample: f64,
    sampled: bool,
}

impl Clock {
    pub fn new(period: f64, timestep: f64) -> Clock {
        Clock { period, timestep, since_sample: 0.0, sampled: false }
    }

    /// As after LIBERO's `env.reset()` (the timer set to 0, then a forced
    /// update) and `env.set_init_state()` (another forced update): the fresh
    /// state is the sample.
    pub fn reset(&mut self) {
        self.since_sample = 0.0;
        for _ in 0..2 {
            self.since_sample += self.timestep;
            self.sampled = true;
        }
    }

    /// One substep's update; whether it samples.
    pub fn tick(&mut self) -> bool {
        self.since_sample += self.timestep;
        let mut sample = false;
        if !self.sampled && self.period >= self.since_sample {
            sample = true;
            self.sampled = true;
        }
        if self.since_sample >= self.period {
            // robosuite samples late (with a warning) if a period passed unsampled.
            sample |= !self.sampled;
            self.since_sample %= self.period;
            self.sampled = false;
        }
        sample
    }

    pub fn save(&self, out: &mut Vec<f64>) {
        out.push(self.since_sample);
        out.push(self.sampled as u8 as f64);
    }

    pub fn load(&mut self, state: &[f64]) {
        self.since_sample = state[0];
        self.sampled = state[1] != 0.0;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn liberos_clock_samples_once_per_step_one_substep_before_its_end() {
        let mut clock = Clock::new(1.0 / 20.0, 0.002);
        clock.reset();
        for step in 0..200 {
            let samples: Vec<usize> = (0..25).filter(|_| clock.tick()).collect();
            // After the two forced updates of a reset, the period ends after
            // substep 23 (0-based 22) and the next substep samples.
            assert_eq!(samples, vec![23], "step {step}");
        }
    }

    #[test]
    fn a_period_without_a_sample_samples_at_its_end() {
        // A timestep longer than the period: every update is late.
        let mut clock = Clock::new(0.001, 0.002);
        assert!(clock.tick() && clock.tick());
        assert!(clock.tick());
    }
}
