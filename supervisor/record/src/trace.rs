//! trace.csv: every cycle of a run, written by the supervised run and the study alike, read
//! back by `replay`.

use std::fs;
use std::io::{BufWriter, Write};
use std::path::Path;

use anyhow::Context;

use crate::CycleRecord;

/// The trace header this version writes and reads.
pub const TRACE_HEADER: &str =
    "k,t,q1,q2,dq1,dq2,qa1,qa2,e1,e2,de1,de2,tau1,tau2,s1,s2,m0hat1,m0hat2,kphat1,kphat2,kdhat1,kdhat2,F1,F2,clamped,answered";

/// trace.csv, one cycle at a time: unique column names and one increasing time column `t`
/// (what PlotJuggler needs); floats written so that they read back bit for bit.
pub struct TraceWriter {
    w: BufWriter<fs::File>,
    path: std::path::PathBuf,
}

impl TraceWriter {
    pub fn create(path: &Path) -> anyhow::Result<Self> {
        let file = fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
        let mut w = BufWriter::new(file);
        writeln!(w, "{TRACE_HEADER}").with_context(|| format!("writing {}", path.display()))?;
        Ok(Self { w, path: path.to_owned() })
    }

    /// One cycle; `answered` false for a state the controller passed over (it has no torque
    /// of its own, but the controller integrated it, so a replay must too).
    pub fn push(&mut self, c: &CycleRecord, answered: bool) -> anyhow::Result<()> {
        self.write(c, answered).with_context(|| format!("writing {}", self.path.display()))
    }

    fn write(&mut self, c: &CycleRecord, answered: bool) -> std::io::Result<()> {
        let (e, de) = (c.e(), c.de());
        writeln!(
            self.w,
            "{},{},{:e},{:e},{:e},{:e},{:e},{:e},{:e},{:e},{:e},{:e},{:e},{:e},{:e},{:e},{:e},{:e},{:e},{:e},{:e},{:e},{:e},{:e},{},{}",
            c.k,
            c.t,
            c.q[0],
            c.q[1],
            c.dq[0],
            c.dq[1],
            c.q_a[0],
            c.q_a[1],
            e[0],
            e[1],
            de[0],
            de[1],
            c.tau[0],
            c.tau[1],
            c.s[0],
            c.s[1],
            c.adaptive_bound[0],
            c.adaptive_bound[1],
            c.kp_hat[0],
            c.kp_hat[1],
            c.kd_hat[0],
            c.kd_hat[1],
            c.uncertainty[0],
            c.uncertainty[1],
            u8::from(c.clamped),
            u8::from(answered)
        )?;
        Ok(())
    }

    pub fn finish(mut self) -> anyhow::Result<()> {
        self.w.flush().with_context(|| format!("writing {}", self.path.display()))
    }
}
