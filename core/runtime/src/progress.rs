//! Progress: a bar with ETA on a terminal, plain periodic lines otherwise.

use std::io::IsTerminal;
use std::time::{Duration, Instant};

use indicatif::{ProgressBar, ProgressStyle};

use crate::case::End;

/// Progress reporting for one run.
pub struct Progress {
    bar: Option<ProgressBar>,
    end: End,
    start: Instant,
    last_line: Instant,
    every: Duration,
    quiet: bool,
    /// The fraction done when this process started (a restart).
    frac0: f64,
}

impl Progress {
    /// Start reporting a run that ends at `end`.
    pub fn new(end: End, every_seconds: f64, quiet: bool) -> Progress {
        let bar = (!quiet && std::io::stderr().is_terminal()).then(|| {
            let len = match end {
                End::Steps(n) => n,
                End::Time(_) => 1000,
            };
            let b = ProgressBar::new(len);
            b.set_style(
                ProgressStyle::with_template("{bar:40} {percent:>3}% {msg} [{elapsed_precise} < {eta_precise}]")
                    .unwrap_or_else(|_| ProgressStyle::default_bar()),
            );
            b
        });
        Progress {
            bar,
            end,
            start: Instant::now(),
            last_line: Instant::now(),
            every: Duration::from_secs_f64(every_seconds),
            quiet,
            frac0: 0.0,
        }
    }

    /// A restarted run: the ETA counts from the state it continues.
    pub fn resume(&mut self, step: u64, time: f64) {
        self.frac0 = self.fraction(step, time).clamp(0.0, 1.0);
        if let Some(b) = &self.bar {
            b.set_position((self.frac0 * b.length().unwrap_or(1) as f64) as u64);
            b.reset_eta();
        }
    }

    fn fraction(&self, step: u64, time: f64) -> f64 {
        match self.end {
            End::Steps(n) => step as f64 / n.max(1) as f64,
            End::Time(t) => time / t,
        }
    }

    /// Report the state after a step.
    pub fn update(&mut self, step: u64, time: f64, unit: &str) {
        if self.quiet {
            return;
        }
        let frac = self.fraction(step, time).clamp(0.0, 1.0);
        if let Some(b) = &self.bar {
            b.set_position((frac * b.length().unwrap_or(1) as f64) as u64);
            b.set_message(format!("step {step} t = {time:.4} {unit}"));
        } else if self.last_line.elapsed() >= self.every {
            self.last_line = Instant::now();
            let el = self.start.elapsed().as_secs_f64();
            let done = frac - self.frac0;
            let eta = if done > 0.0 { el * (1.0 - frac) / done } else { f64::NAN };
            eprintln!(
                "mesoflow: step {step}, t = {time:.4} {unit} ({:.1}%), elapsed {el:.1} s, ETA {eta:.1} s",
                100.0 * frac
            );
        }
    }

    /// Close the bar.
    pub fn finish(&self) {
        if let Some(b) = &self.bar {
            b.finish_and_clear();
        }
    }
}
