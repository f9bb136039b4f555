//! The session log: one MCAP file (zstd chunks, JSON messages on JSON-schema channels,
//! readable by standard MCAP tools such as `mcap info` / Foxglove).
//!
//! Topics: `/session` (start and end records: rig, options, resume info, outcome),
//! `/plan` (the plan file), `/command` and `/reply` (every request to and reply from a
//! device), `/pose` (robot states at settle and fire), `/scan` (surface heightfields),
//! `/shot` (per shot: `fire` logged — and flushed to disk — *before* the laser opens,
//! then `done`), `/metrics`, `/event` (window cleaning, watchdog, errors, stops).
//!
//! Beside them, channels Foxglove draws (see [`crate::foxglove`]): `/tf`, `/flange_pose`,
//! `/scan_grid`, `/shot_markers` and `/log` (every `/event` record again, as a
//! `foxglove.Log`).
//!
//! The chunk is flushed after every shot record, so a log cut off by a crash still
//! holds every shot that was fired; [`read_log`] reads up to the first damaged record.

use crate::error::{HwError, Result};
use serde_json::{json, Value};
use std::collections::{BTreeMap, BTreeSet};
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

/// Topics and the JSON schema title of each.
pub const TOPICS: [&str; 10] = [
    "/session", "/plan", "/command", "/reply", "/pose", "/scan", "/stitch", "/shot", "/metrics", "/event",
];

/// An open session log.
pub struct SessionLog {
    writer: Option<mcap::Writer<BufWriter<File>>>,
    channels: BTreeMap<&'static str, u16>,
    seq: u32,
    path: PathBuf,
    /// The same file, for `fdatasync` (the writer owns the other handle).
    file: File,
    syncs: u64,
}

fn log_err(path: &Path, e: impl std::fmt::Display) -> HwError {
    HwError::Log {
        path: path.display().to_string(),
        message: e.to_string(),
    }
}

/// Nanoseconds since the Unix epoch: the log time of a record written now.
pub fn now_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

impl SessionLog {
    /// Creates `path` (replacing it) with one channel per topic.
    pub fn create(path: &Path) -> Result<Self> {
        if let Some(d) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(d).map_err(|e| log_err(path, e))?;
        }
        let f = File::create(path).map_err(|e| log_err(path, e))?;
        let file = f.try_clone().map_err(|e| log_err(path, e))?;
        let mut w = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            .profile("")
            .library("rats-hardware")
            .create(BufWriter::new(f))
            .map_err(|e| log_err(path, e))?;
        let mut channels = BTreeMap::new();
        for t in TOPICS {
            let schema = json!({
                "title": format!("rats{}", t.replace('/', ".")),
                "type": "object",
                "description": format!("RATS session log topic {t}"),
                "additionalProperties": true
            });
            let sid = w
                .add_schema(
                    &format!("rats{}", t.replace('/', ".")),
                    "jsonschema",
                    schema.to_string().as_bytes(),
                )
                .map_err(|e| log_err(path, e))?;
            let cid = w
                .add_channel(sid, t, "json", &BTreeMap::new())
                .map_err(|e| log_err(path, e))?;
            channels.insert(t, cid);
        }
        for (t, name) in crate::foxglove::CHANNELS {
            let schema = crate::foxglove::schema(name).ok_or_else(|| log_err(path, format!("no schema {name}")))?;
            let sid = w
                .add_schema(name, "jsonschema", schema.to_string().as_bytes())
                .map_err(|e| log_err(path, e))?;
            let cid = w
                .add_channel(sid, t, "json", &BTreeMap::new())
                .map_err(|e| log_err(path, e))?;
            channels.insert(t, cid);
        }
        Ok(SessionLog {
            writer: Some(w),
            channels,
            seq: 0,
            path: path.to_path_buf(),
            file,
            syncs: 0,
        })
    }

    /// [`SessionLog::flush`], then `fdatasync`: what was written survives a power cut,
    /// not only a crash of this process.
    pub fn sync(&mut self) -> Result<()> {
        self.flush()?;
        self.file.sync_data().map_err(|e| log_err(&self.path, e))?;
        self.syncs += 1;
        Ok(())
    }

    /// How many times the log was synced to disk.
    pub fn syncs(&self) -> u64 {
        self.syncs
    }

    /// The file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Writes one message on `topic` now; an `/event` record goes out on `/log` too.
    pub fn write(&mut self, topic: &str, msg: &Value) -> Result<()> {
        let t = now_ns();
        self.write_at(topic, t, msg)?;
        if topic == "/event" {
            self.write_at("/log", t, &crate::foxglove::log_of_event(t, msg))?;
        }
        Ok(())
    }

    /// Writes one message on `topic` with log time `t` (ns since the epoch): the time a
    /// Foxglove message carries in its `timestamp`.
    pub fn write_at(&mut self, topic: &str, t: u64, msg: &Value) -> Result<()> {
        let id = *self
            .channels
            .get(topic)
            .ok_or_else(|| log_err(&self.path, format!("unknown topic {topic}")))?;
        let w = self
            .writer
            .as_mut()
            .ok_or_else(|| log_err(&self.path, "log already finished"))?;
        self.seq += 1;
        w.write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id: id,
                sequence: self.seq,
                log_time: t,
                publish_time: t,
            },
            msg.to_string().as_bytes(),
        )
        .map_err(|e| log_err(&self.path, e))
    }

    /// Ends the current chunk and flushes it to the file.
    pub fn flush(&mut self) -> Result<()> {
        match self.writer.as_mut() {
            Some(w) => w.flush().map_err(|e| log_err(&self.path, e)),
            None => Ok(()),
        }
    }

    /// Writes the summary section and closes the file.
    pub fn finish(&mut self) -> Result<()> {
        if let Some(mut w) = self.writer.take() {
            w.finish().map_err(|e| log_err(&self.path, e))?;
        }
        Ok(())
    }
}

impl Drop for SessionLog {
    fn drop(&mut self) {
        let _ = self.finish();
    }
}

/// What a session log holds.
#[derive(Clone, Debug, Default)]
pub struct LogContents {
    /// Messages per topic.
    pub counts: BTreeMap<String, usize>,
    /// The plan, if logged.
    pub plan: Option<Value>,
    /// `/session` records.
    pub sessions: Vec<Value>,
    /// Indices of shots whose laser was (or may have been) opened, this log and the
    /// sessions it resumed.
    pub fired: BTreeSet<usize>,
    /// Indices of shots confirmed done.
    pub done: BTreeSet<usize>,
    /// Each confirmed shot's on-time as the executor measured it (s) and the keepalives
    /// sent during it, in log order.
    pub exposures: Vec<(f64, u64)>,
    /// `/event` records of kind `error`.
    pub errors: Vec<String>,
    /// Every `/event` record (window cleanings, stops, the closed loop's events).
    pub events: Vec<Value>,
    /// The last `/metrics` record.
    pub metrics: Option<Value>,
    /// Whether the file ends with a valid summary and footer (it was finished).
    pub finished: bool,
    /// The first damage, when the file is damaged or cut off inside a record: where it
    /// starts and what is wrong (`damaged from byte N: …`); everything before it was read.
    pub damaged: Option<String>,
    /// The byte offset where the damage starts.
    pub damaged_at: Option<u64>,
}

impl LogContents {
    /// Shots whose `fire` record is in the log (or in a session it resumed) but whose
    /// `done` record is not: the laser may have opened. A resume never repeats them.
    pub fn unconfirmed(&self) -> Vec<usize> {
        self.fired.difference(&self.done).copied().collect()
    }
}

/// Reads a session log (a cut-off or damaged one up to its first damaged record; see
/// [`crate::mcap_read`]). An error only when nothing of it is a session log: not MCAP, or
/// not even its Header record can be read.
pub fn read_log(path: &Path) -> Result<LogContents> {
    use std::io::{Read, Seek, SeekFrom};
    let mut f = File::open(path).map_err(|e| log_err(path, e))?;
    let file_len = f.metadata().map_err(|e| log_err(path, e))?.len();
    // Finished: the file ends with a Footer record and the magic.
    let mut tail = Vec::new();
    if file_len >= 64 {
        f.seek(SeekFrom::Start(file_len - 64)).map_err(|e| log_err(path, e))?;
        f.by_ref()
            .take(64)
            .read_to_end(&mut tail)
            .map_err(|e| log_err(path, e))?;
        f.seek(SeekFrom::Start(0)).map_err(|e| log_err(path, e))?;
    }
    let mut c = LogContents {
        finished: crate::mcap_read::has_footer(&tail),
        ..Default::default()
    };
    let walk = crate::mcap_read::walk(std::io::BufReader::new(f), file_len, &mut |m| {
        let topic = m.topic;
        *c.counts.entry(topic.to_string()).or_default() += 1;
        let v: Value = serde_json::from_slice(m.data)
            .map_err(|e| format!("{topic} message at byte {} is not JSON: {e}", m.offset))?;
        match topic {
            "/plan" => c.plan = Some(v),
            "/session" => {
                if let Some(a) = v["already_fired"].as_array() {
                    c.fired.extend(a.iter().filter_map(|x| x.as_u64()).map(|x| x as usize));
                }
                c.sessions.push(v);
            }
            "/shot" => {
                let i = v["index"].as_u64().map(|x| x as usize);
                match (v["phase"].as_str(), i) {
                    (Some("fire"), Some(i)) => {
                        c.fired.insert(i);
                    }
                    (Some("done"), Some(i)) => {
                        c.done.insert(i);
                        if let Some(e) = v["exposure_s"].as_f64() {
                            c.exposures.push((e, v["keepalives"].as_u64().unwrap_or(0)));
                        }
                    }
                    _ => {}
                }
            }
            "/event" => {
                if v["kind"] == "error" {
                    c.errors.push(v["message"].as_str().unwrap_or_default().to_string());
                }
                c.events.push(v);
            }
            "/metrics" => c.metrics = Some(v),
            _ => {}
        }
        Ok(())
    })
    .map_err(|e| log_err(path, e))?;
    if !walk.header {
        let why = walk
            .damage
            .map(|d| d.to_string())
            .unwrap_or_else(|| "the file holds no records".into());
        return Err(log_err(path, format!("not a readable session log: {why}")));
    }
    c.damaged_at = walk.damage.as_ref().map(|d| d.offset);
    c.damaged = walk.damage.map(|d| d.to_string());
    Ok(c)
}

/// A human summary of a log (`rats log summary`).
pub fn summary(path: &Path) -> Result<String> {
    let c = read_log(path)?;
    let mut s = format!("{}\n", path.display());
    s += &format!(
        "  file: {}{}\n",
        if c.finished {
            "finished (summary and footer present)"
        } else {
            "NOT finished (no footer: the session was cut off)"
        },
        c.damaged
            .as_ref()
            .map(|d| format!("; read up to the last good record, {d}"))
            .unwrap_or_default()
    );
    for (t, n) in &c.counts {
        s += &format!("  {t:<10} {n:>6} messages\n");
    }
    let planned = c.plan.as_ref().and_then(|p| p["shots"].as_array()).map(|a| a.len());
    s += &format!(
        "  shots: {} planned, {} fired (laser opened), {} confirmed done\n",
        planned.map(|n| n.to_string()).unwrap_or("?".into()),
        c.fired.len(),
        c.done.len()
    );
    if !c.exposures.is_empty() {
        let mut on: Vec<f64> = c.exposures.iter().map(|e| e.0 * 1e3).collect();
        on.sort_by(f64::total_cmp);
        let keepalives: u64 = c.exposures.iter().map(|e| e.1).sum();
        s += &format!(
            "  exposures: {} ended by the executor, on {:.2} ms median, {:.2} ms at most; {keepalives} keepalives\n",
            on.len(),
            on[on.len() / 2],
            on[on.len() - 1]
        );
    }
    let unconfirmed = c.unconfirmed();
    if !unconfirmed.is_empty() {
        s += &format!(
            "  fired but never confirmed done (the laser may have opened; inspect the tissue there): shots {unconfirmed:?}\n"
        );
    }
    for sess in &c.sessions {
        if sess["kind"] == "end" {
            s += &format!("  outcome: {}\n", sess["outcome"].as_str().unwrap_or("?"));
        }
    }
    for e in &c.errors {
        s += &format!("  error: {e}\n");
    }
    if let Some(m) = &c.metrics {
        s += &format!("  metrics: {m}\n");
    }
    Ok(s)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_log_reads_back_and_a_cut_off_log_keeps_its_flushed_shots() {
        let dir = std::env::temp_dir().join(format!("rats-log-{}", std::process::id()));
        let p = dir.join("s.mcap");
        let mut l = SessionLog::create(&p).unwrap();
        l.write("/plan", &json!({"shots": [1, 2, 3]})).unwrap();
        l.write("/shot", &json!({"index": 0, "phase": "fire"})).unwrap();
        l.write("/shot", &json!({"index": 0, "phase": "done"})).unwrap();
        l.flush().unwrap();
        l.write("/shot", &json!({"index": 1, "phase": "fire"})).unwrap();
        l.flush().unwrap();
        // Simulate a crash: copy the file as it is now, before finishing.
        let cut = dir.join("cut.mcap");
        std::fs::copy(&p, &cut).unwrap();
        l.finish().unwrap();
        let c = read_log(&p).unwrap();
        assert!(c.finished && c.damaged.is_none());
        assert_eq!(c.fired, BTreeSet::from([0, 1]));
        assert_eq!(c.done, BTreeSet::from([0]));
        let c = read_log(&cut).unwrap();
        assert!(!c.finished);
        assert_eq!(c.fired, BTreeSet::from([0, 1]), "flushed shots survive a crash");
        assert!(summary(&cut).unwrap().contains("NOT finished"));
        std::fs::remove_dir_all(&dir).ok();
    }

    /// The file the crash-recovery path met: the MCAP magic and 200 bytes of 0xFF.
    fn magic_then_ff() -> Vec<u8> {
        let mut b = mcap::MAGIC.to_vec();
        b.extend_from_slice(&[0xFF; 200]);
        b
    }

    #[test]
    fn magic_then_0xff_is_an_error_naming_the_file_and_the_damaged_byte() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("bad.mcap");
        std::fs::write(&p, magic_then_ff()).unwrap();
        let e = read_log(&p).unwrap_err().to_string();
        assert!(
            e.contains("bad.mcap") && e.contains("damaged from byte 8") && e.contains("opcode 0xff"),
            "{e}"
        );
        let e = crate::sessions::resume_info(&p).unwrap_err().to_string();
        assert!(e.contains("bad.mcap") && e.contains("damaged from byte 8"), "{e}");
    }

    /// Upstream bug, kept as a reproduction: mcap 0.26.0's `MessageStream` (through
    /// `read::ChunkFlattener`, which sets no record length limit) reaches
    /// `sans_io::LinearReader::next_event`, whose `consume!(OPCODE_LEN_SIZE + len)` with a
    /// record length of 2^64 − 1 overflows: a debug build panics "attempt to add with
    /// overflow", a release build wraps to 8 and panics "range start index 9 out of range
    /// for slice of length 8". This is why the log is read by `mcap_read`, not the crate.
    /// When this test fails, the crate has been fixed.
    #[test]
    fn mcap_crate_linear_reader_panics_on_a_huge_record_length() {
        let b = magic_then_ff();
        let prev = std::panic::take_hook();
        std::panic::set_hook(Box::new(|_| {}));
        let r = std::panic::catch_unwind(|| {
            mcap::MessageStream::new_with_options(&b, mcap::read::Options::IgnoreEndMagic.into()).map(|s| s.count())
        });
        std::panic::set_hook(prev);
        assert!(
            r.is_err(),
            "mcap's MessageStream no longer panics on magic + 200 × 0xFF"
        );
    }

    #[test]
    fn a_damaged_chunk_keeps_the_records_before_it_and_names_its_offset() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("s.mcap");
        let mut l = SessionLog::create(&p).unwrap();
        l.write("/plan", &json!({"shots": [1, 2, 3]})).unwrap();
        l.write("/shot", &json!({"index": 0, "phase": "fire"})).unwrap();
        l.flush().unwrap();
        let first_chunk_end = std::fs::metadata(&p).unwrap().len();
        l.write("/shot", &json!({"index": 1, "phase": "fire"})).unwrap();
        l.flush().unwrap();
        l.finish().unwrap();
        let mut b = std::fs::read(&p).unwrap();
        // Flip a byte well inside the second chunk's compressed records.
        let k = first_chunk_end as usize + 60;
        b[k] ^= 0x5a;
        std::fs::write(&p, &b).unwrap();
        let c = read_log(&p).unwrap();
        assert_eq!(c.fired, BTreeSet::from([0]), "the first chunk's shot survives");
        let at = c.damaged_at.unwrap();
        assert!(
            at >= 8 && at < k as u64,
            "damage starts at the damaged record, byte {at}"
        );
        assert!(c.damaged.as_ref().unwrap().contains(&format!("byte {at}")));
        assert!(summary(&p).unwrap().contains(&format!("damaged from byte {at}")));
    }
}
