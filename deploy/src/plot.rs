//! `corra plot RECORDING`: the demo's report (summary, metrics JSON, CSV, Fig. 3 and
//! Fig. 4 plots) for a controller flight recording (`[controller] recorder_path`; the
//! file format is documented in `docs/controller.md`: a 64-byte header, then one
//! fixed-size record per cycle holding the frame, the advice and the command).

use crate::report::{self, Geometry, Recording};
use anyhow::{Context, Result, bail};
use controller::Params;
use controller::config::Config;
use shm_types::record::{HEADER_LEN, Header, REC_HAS_ADVICE, REC_HAS_FRAME, RECORD_LEN, Record};
use std::io::Read;
use std::path::{Path, PathBuf};

#[derive(Debug, clap::Args)]
pub struct PlotArgs {
    /// The flight recording (controller `recorder_path`).
    #[arg(value_name = "RECORDING")]
    pub recording: PathBuf,
    /// The config the recording was made with (footprints, road, corridor); default: the
    /// built-in full-scale defaults.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Times of the trajectory snapshots (Fig. 3), s, comma-separated.
    #[arg(long, default_value = "1,5,7,10", value_name = "T,..")]
    pub snapshots: String,
    /// Report folder (default: RECORDING.report next to the recording).
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
}

/// What was read from a recording file.
pub struct Loaded {
    pub header: Header,
    pub rec: Recording,
    pub records: u64,
    /// Bytes of an incomplete last record (a recording cut off by a crash), ignored.
    pub trailing_bytes: usize,
}

/// Reads a recording: header, then whole records. A truncated last record is reported
/// and ignored; any other problem is an error naming the record.
pub fn load<R: Read>(mut input: R, origin: &str) -> Result<Loaded> {
    let mut head = [0u8; HEADER_LEN];
    let mut got = 0;
    while got < HEADER_LEN {
        let n = input
            .read(&mut head[got..])
            .with_context(|| format!("reading {origin}"))?;
        if n == 0 {
            break;
        }
        got += n;
    }
    let header = Header::from_bytes(&head[..got]).map_err(|e| anyhow::anyhow!("{origin}: {e}"))?;
    let mut rec = Recording::default();
    let mut buf = vec![0u8; RECORD_LEN];
    let mut records = 0u64;
    let (mut last_frame, mut last_cmd, mut last_adv) = (None, None, None);
    loop {
        let mut got = 0;
        while got < RECORD_LEN {
            let n = input
                .read(&mut buf[got..])
                .with_context(|| format!("reading {origin}"))?;
            if n == 0 {
                break;
            }
            got += n;
        }
        if got == 0 {
            return Ok(Loaded {
                header,
                rec,
                records,
                trailing_bytes: 0,
            });
        }
        if got < RECORD_LEN {
            return Ok(Loaded {
                header,
                rec,
                records,
                trailing_bytes: got,
            });
        }
        let r: Box<Record> = Record::from_bytes(&buf)
            .map_err(|e| anyhow::anyhow!("{origin}: record {records}: {e}"))?;
        records += 1;
        if r.flags & REC_HAS_FRAME != 0 && last_frame != Some(r.frame.seq) {
            last_frame = Some(r.frame.seq);
            rec.push_frame(&r.frame);
        }
        if r.flags & REC_HAS_ADVICE != 0 && last_adv != Some(r.advice.seq) {
            last_adv = Some(r.advice.seq);
            rec.push_advice(&r.advice);
        }
        if last_cmd != Some(r.command.seq) {
            last_cmd = Some(r.command.seq);
            rec.push_command(&r.command);
        }
    }
}

pub fn run(args: &PlotArgs) -> Result<()> {
    let snapshots = report::plots::parse_snapshots(&args.snapshots)
        .map_err(|e| anyhow::anyhow!("--snapshots {:?}: {e}", args.snapshots))?;
    let cfg = match &args.config {
        Some(p) => Config::load(p)?,
        None => Config::default(),
    };
    let origin = args.recording.display().to_string();
    let file = std::fs::File::open(&args.recording).with_context(|| format!("opening {origin}"))?;
    let loaded = load(std::io::BufReader::new(file), &origin)?;
    eprintln!(
        "corra plot: {origin}: {} records, controller period {} us",
        loaded.records,
        loaded.header.period_ns / 1000
    );
    if loaded.trailing_bytes > 0 {
        eprintln!(
            "corra plot: {origin}: ignored an incomplete last record ({} of {RECORD_LEN} bytes)",
            loaded.trailing_bytes
        );
    }
    if loaded.rec.frames.is_empty() {
        bail!(
            "{origin}: {} records but none with a traffic frame: nothing to plot",
            loaded.records
        );
    }
    let out = args.out.clone().unwrap_or_else(|| {
        let mut s = args.recording.clone().into_os_string();
        s.push(".report");
        PathBuf::from(s)
    });
    write_report(
        &loaded.rec,
        &cfg,
        &out,
        &format!("recording {}", file_name(&args.recording)),
        &snapshots,
    )?;
    Ok(())
}

fn file_name(p: &Path) -> String {
    p.file_name().map_or_else(
        || p.display().to_string(),
        |n| n.to_string_lossy().into_owned(),
    )
}

/// Writes summary, metrics, CSV and plots into `out` and prints the summary.
pub fn write_report(
    rec: &Recording,
    cfg: &Config,
    out: &Path,
    title: &str,
    snapshots: &[f64],
) -> Result<()> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let params = Params::from_config(cfg);
    let geometry = Geometry::from_params(&params);
    let metrics = report::compute(rec, &geometry);
    std::fs::write(
        out.join("metrics.json"),
        serde_json::to_string_pretty(&metrics)?,
    )?;
    report::write_csv(rec, out)?;
    let summary = report::summary_text(&metrics).replacen(
        "corra demo summary",
        "corra flight recording summary",
        1,
    );
    std::fs::write(out.join("summary.txt"), &summary)?;
    let files = report::plots::write_all(
        &report::plots::PlotInput {
            rec,
            params: &params,
            geometry,
            title,
            snapshots,
        },
        out,
    )?;
    print!("{summary}");
    println!("report: {}", out.display());
    for f in files {
        println!("  {}", f.display());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use controller::daemon::recorder::RecordWriter;
    use shm_types::{OBJ_VALID, ObjectState};

    /// A recording of `n` cycles at 100 Hz: ego at 20 m/s in lane 0, one obstacle at
    /// 10 m/s ahead in lane 1 (a clean pass).
    fn recording(n: u64) -> Vec<u8> {
        let mut out = Vec::new();
        let header = Header::new(7, 10_000_000, 1_000_000_000);
        let mut w = RecordWriter::new(&mut out, &header).expect("header");
        for k in 0..n {
            let t = k as f64 * 0.01;
            let stamp = 1_000_000_000 + k * 10_000_000;
            let mut r = Record {
                flags: REC_HAS_FRAME,
                cycle: k,
                now_ns: stamp,
                ..Default::default()
            };
            r.frame.seq = k + 1;
            r.frame.stamp_ns = stamp;
            r.frame.ego = ObjectState {
                x: 20.0 * t,
                y: 2.0,
                vx: 20.0,
                flags: OBJ_VALID,
                ..Default::default()
            };
            r.frame.n_obstacles = 1;
            r.frame.obstacles[0] = ObjectState {
                x: 40.0 + 10.0 * t,
                y: 6.0,
                vx: 10.0,
                id: 3,
                flags: OBJ_VALID,
                ..Default::default()
            };
            r.command.seq = k + 1;
            r.command.stamp_ns = stamp;
            r.command.mode = shm_types::MODE_NORMAL;
            r.command.n_obstacles = 1;
            r.command.lambda[0] = shm_types::LambdaUsed {
                obstacle_id: 3,
                lambda: -1,
                source: shm_types::LAMBDA_SRC_RULES,
                reason: shm_types::LREASON_NOT_LLM,
            };
            w.write(&r).expect("record");
        }
        w.flush().expect("flush");
        out
    }

    #[test]
    fn a_recording_loads_into_frames_and_commands() {
        let bytes = recording(600);
        let l = load(&bytes[..], "mem").expect("loads");
        assert_eq!(l.records, 600);
        assert_eq!(l.trailing_bytes, 0);
        assert_eq!(l.rec.frames.len(), 600);
        assert_eq!(l.rec.commands.len(), 600);
        let p = Params::default();
        let m = report::compute(&l.rec, &Geometry::from_params(&p));
        assert_eq!(m.collisions, 0);
        // Lane centres 2 and 6 with 1.8 m wide cars: 2.2 m between the sides.
        assert!((m.min_gap_m.expect("gap") - 2.2).abs() < 1e-9);
        // Passed when 20t - 2.25 > 40 + 10t + 2.25: t > 4.45 s.
        let ttp = m.time_to_pass_s.expect("passed");
        assert!((ttp - 4.46).abs() < 0.011, "{ttp}");
        assert_eq!(m.lambda_segments.len(), 1);
    }

    #[test]
    fn a_truncated_recording_keeps_its_whole_records() {
        let bytes = recording(10);
        let cut = &bytes[..bytes.len() - 100];
        let l = load(cut, "mem").expect("loads");
        assert_eq!(l.records, 9);
        assert_eq!(l.trailing_bytes, RECORD_LEN - 100);
    }

    #[test]
    fn bad_files_give_errors_that_say_what_is_wrong() {
        let e = load(&b"hello"[..], "x.rec")
            .err()
            .expect("refused")
            .to_string();
        assert!(e.contains("x.rec") && e.contains("header"), "{e}");
        let e = load(&[0u8; 200][..], "x.rec")
            .err()
            .expect("refused")
            .to_string();
        assert!(e.contains("CORRAREC"), "{e}");
        let mut bytes = recording(3);
        // Break the second record's magic.
        let at = HEADER_LEN + RECORD_LEN;
        bytes[at] ^= 0xff;
        let e = load(&bytes[..], "x.rec")
            .err()
            .expect("refused")
            .to_string();
        assert!(e.contains("record 1") && e.contains("magic"), "{e}");
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(32))]
        /// Arbitrary bytes after a valid header never panic the loader or the metrics.
        #[test]
        fn arbitrary_record_bytes_never_panic(
            tail in proptest::collection::vec(proptest::prelude::any::<u8>(), 0..(3 * RECORD_LEN)),
            keep_magic in proptest::prelude::any::<bool>(),
        ) {
            let mut bytes = recording(0);
            let mut tail = tail;
            if keep_magic {
                for chunk in tail.chunks_mut(RECORD_LEN) {
                    if chunk.len() >= 4 {
                        chunk[..4].copy_from_slice(b"CREC");
                    }
                    if chunk.len() >= 32 {
                        chunk[24..28].copy_from_slice(&0u32.to_le_bytes());
                    }
                }
            }
            bytes.extend_from_slice(&tail);
            if let Ok(l) = load(&bytes[..], "fuzz") {
                let _ = report::compute(&l.rec, &Geometry::from_params(&Params::default()));
                let _ = report::summary_text(&report::compute(&l.rec, &Geometry::from_params(&Params::default())));
            }
        }
    }
}
