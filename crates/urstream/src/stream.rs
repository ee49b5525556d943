//! The stream: a command slot, an optional sampled trajectory, and the OS thread that answers each
//! realtime frame with one reverse-interface message.
//!
//! Lock discipline: the thread takes the shared lock once per cycle, after the frame is parsed, to pick the
//! setpoint, send it (a non-blocking 32-byte send), publish the frame and log the cycle. Callers (the
//! Python binding, with the GIL released) take the same lock briefly to store commands or read snapshots.

use std::collections::VecDeque;
use std::os::fd::{AsRawFd, BorrowedFd, OwnedFd, RawFd};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::Duration;

use crate::clock::monotonic;
use crate::error::{value, Error};
use crate::frame::{Frame, Splitter};
use crate::log::Log;
use crate::message::{self, mode};
use crate::trajectory::{self, Limits};

/// Freedrive actions (word 1 of a FREEDRIVE message).
pub mod freedrive {
    pub const STOP: i32 = -1;
    pub const NOOP: i32 = 0;
    pub const START: i32 = 1;
}

/// Settings of a stream.
#[derive(Debug, Clone)]
pub struct Config {
    /// Control period, s (0.008 on a CB3, 0.002 on an e-Series).
    pub period: f64,
    /// The program's read timeout sent with every message, ms.
    pub read_timeout_ms: i32,
    /// The thread's poll timeout, ms (the stale limit: no frame for this long is reported by the readers).
    pub poll_timeout_ms: i32,
    /// SCHED_FIFO priority of the thread (None: normal scheduling).
    pub realtime_priority: Option<i32>,
    /// Timer slack of the thread, ns (None leaves it).
    pub timer_slack_ns: Option<u64>,
    /// Sleep until this long before the expected frame, then poll the socket without sleeping until it
    /// arrives (0: block in poll). Lowers the wake-up latency at the cost of that much CPU per period.
    pub spin_s: f64,
    /// Joint limits and the step limit for every servoj setpoint sent.
    pub limits: Limits,
    /// A storm: at least `storm_late` late cycles (frames that arrived in a batch, so a period went
    /// without a fresh setpoint) within the last `storm_window` cycles. 0 disables the check.
    pub storm_late: u32,
    pub storm_window: u32,
    /// Rows kept in the timing log.
    pub log_capacity: usize,
    /// Accepted frame lengths (empty: every known layout).
    pub accepted_lengths: Vec<u32>,
}

/// Something the owner must act on, in the order it happened.
#[derive(Debug, Clone, PartialEq)]
pub enum Event {
    /// A setup step was refused (SCHED_FIFO, timer slack); the stream runs on without it.
    Warning(String),
    /// The control program closed the reverse interface or stopped reading: nothing more is sent to it.
    ProgramEnded(String),
    /// The STOPPED message went out: the program brakes and ends.
    StoppedByHost,
    /// The realtime connection failed: the thread ended, nothing more is sent.
    LinkLost(String),
    /// The stream holds (IDLE) after an invalid setpoint or a missed-deadline storm.
    Fault(String),
}

/// The last published frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Snapshot {
    /// Frames received since the start.
    pub frames: u64,
    /// Frames that arrived in the batch of the last cycle.
    pub batch: usize,
    /// Host receive time, CLOCK_MONOTONIC s.
    pub t_recv: f64,
    /// The raw bytes of the newest frame.
    pub raw: Vec<u8>,
}

/// Counters since the start (or the last log clear).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Stats {
    pub cycles: u64,
    pub sent: u64,
    /// Cycles that answered more than one frame.
    pub late_cycles: u64,
    /// Periods without a fresh setpoint: frames beyond the first in a batch, plus cycles in which
    /// nothing was sent while the program was attached.
    pub missed_periods: u64,
    pub bad_frames: u64,
    pub skipped_bytes: u64,
    pub faults: u64,
}

#[derive(Debug, Clone, Copy)]
struct Command {
    mode: i32,
    values: [f64; 6],
    target_time: f64,
    fresh: bool,
    speed_deadline: f64,
    freedrive_action: i32,
}

#[derive(Debug)]
struct Trajectory {
    setpoints: Vec<[f64; 6]>,
    next: usize,
}

#[derive(Debug)]
struct Shared {
    cmd: Command,
    traj: Option<Trajectory>,
    sent_target: Option<[f64; 6]>,
    reverse: Option<OwnedFd>,
    frames: u64,
    batch: usize,
    t_recv: f64,
    raw: Vec<u8>,
    last_q: Option<[f64; 6]>,
    events: VecDeque<Event>,
    fault: Option<String>,
    link_error: Option<String>,
    ended: bool,
    log: Log,
    stats: Stats,
    late_ring: VecDeque<bool>,
    late_in_window: u32,
}

type SharedLock = Arc<(Mutex<Shared>, Condvar)>;

/// A running stream (see the module docs). Dropping it asks the thread to end.
#[derive(Debug)]
pub struct Stream {
    shared: SharedLock,
    stop: Arc<AtomicBool>,
    thread: Mutex<Option<JoinHandle<()>>>,
    cfg: Config,
}

fn lock(s: &SharedLock) -> MutexGuard<'_, Shared> {
    // A panic in the thread cannot leave the slot half-written in a way that matters more than stopping:
    // keep serving the owner's reads.
    s.0.lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
}

fn errno_text() -> String {
    std::io::Error::last_os_error().to_string()
}

impl Stream {
    /// Start the thread on the connected realtime socket `rt` (the stream keeps its own duplicate of it;
    /// shutting the socket down wakes the thread).
    pub fn start(rt: BorrowedFd<'_>, cfg: Config) -> Result<Stream, Error> {
        if !(cfg.period.is_finite() && cfg.period > 0.0 && cfg.period <= 0.1) {
            return Err(value(format!(
                "stream: period must be in (0, 0.1] s, got {}",
                cfg.period
            )));
        }
        if cfg.read_timeout_ms <= 0 || cfg.poll_timeout_ms <= 0 {
            return Err(value("stream: read and poll timeouts must be > 0 ms"));
        }
        if let Some(p) = cfg.realtime_priority {
            if !(1..=99).contains(&p) {
                return Err(value(format!(
                    "stream: realtime priority must be 1..99, got {p}"
                )));
            }
        }
        if !(cfg.spin_s.is_finite() && (0.0..=0.002).contains(&cfg.spin_s)) {
            return Err(value(format!(
                "stream: spin_s must be in [0, 0.002] s, got {}",
                cfg.spin_s
            )));
        }
        if cfg.storm_late > 0 && cfg.storm_window < cfg.storm_late {
            return Err(value(format!(
                "stream: storm window {} must be >= its late-cycle count {}",
                cfg.storm_window, cfg.storm_late
            )));
        }
        let fd = rt
            .try_clone_to_owned()
            .map_err(|e| value(format!("stream: cannot duplicate the realtime socket: {e}")))?;
        let shared: SharedLock = Arc::new((
            Mutex::new(Shared {
                cmd: Command {
                    mode: mode::IDLE,
                    values: [0.0; 6],
                    target_time: f64::NAN,
                    fresh: false,
                    speed_deadline: f64::INFINITY,
                    freedrive_action: freedrive::NOOP,
                },
                traj: None,
                sent_target: None,
                reverse: None,
                frames: 0,
                batch: 0,
                t_recv: f64::NAN,
                raw: Vec::new(),
                last_q: None,
                events: VecDeque::new(),
                fault: None,
                link_error: None,
                ended: false,
                log: Log::new(cfg.log_capacity),
                stats: Stats::default(),
                late_ring: VecDeque::with_capacity(cfg.storm_window as usize),
                late_in_window: 0,
            }),
            Condvar::new(),
        ));
        let stop = Arc::new(AtomicBool::new(false));
        let thread = {
            let (shared, stop, cfg) = (Arc::clone(&shared), Arc::clone(&stop), cfg.clone());
            std::thread::Builder::new()
                .name("ur-servo-native".into())
                .spawn(move || run(&shared, &stop, &fd, &cfg))
                .map_err(|e| value(format!("stream: cannot start the thread: {e}")))?
        };
        Ok(Stream {
            shared,
            stop,
            thread: Mutex::new(Some(thread)),
            cfg,
        })
    }

    #[must_use]
    pub fn config(&self) -> &Config {
        &self.cfg
    }

    /// Ask the thread to end (it does at its next wake-up: shut the realtime socket down to wake it now).
    pub fn stop(&self) {
        self.stop.store(true, Ordering::SeqCst);
    }

    /// Wait up to `timeout` for the thread to end; true if it did.
    pub fn join(&self, timeout: Duration) -> bool {
        let (m, cv) = &*self.shared;
        let g = m.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        let (g, _) = cv
            .wait_timeout_while(g, timeout, |s| !s.ended)
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        let ended = g.ended;
        drop(g);
        if ended {
            let handle = self
                .thread
                .lock()
                .unwrap_or_else(std::sync::PoisonError::into_inner)
                .take();
            if let Some(t) = handle {
                let _ = t.join();
            }
        }
        ended
    }

    // ---- the command slot ------------------------------------------------------------------------------

    /// A program is about to start: idle, every stored setpoint is `q_now`, no trajectory, no fault.
    pub fn reset(&self, q_now: [f64; 6]) {
        let mut s = lock(&self.shared);
        s.cmd = Command {
            mode: mode::IDLE,
            values: q_now,
            target_time: f64::NAN,
            fresh: false,
            speed_deadline: f64::INFINITY,
            freedrive_action: freedrive::NOOP,
        };
        s.traj = None;
        s.sent_target = None;
        s.fault = None;
    }

    fn check_commandable(s: &Shared, what: &str) -> Result<(), Error> {
        if let Some(f) = &s.fault {
            return Err(Error::State(format!(
                "{what} refused: the stream holds after a fault ({f}); stop and restart the program"
            )));
        }
        if s.cmd.mode == mode::FREEDRIVE {
            return Err(Error::State(format!(
                "{what} refused: in freedrive; call freedrive(False) first"
            )));
        }
        Ok(())
    }

    /// Store a servoj target `(6,)` rad that came at monotonic `t_call` (checked against the joint limits
    /// here, and against the step limit when it is sent).
    pub fn servoj(&self, q: [f64; 6], t_call: f64) -> Result<(), Error> {
        self.cfg.limits.check_point(&q, "servoj target")?;
        let mut s = lock(&self.shared);
        Self::check_commandable(&s, "servoj")?;
        s.traj = None;
        s.cmd.mode = mode::SERVOJ;
        s.cmd.values = q;
        s.cmd.target_time = t_call;
        s.cmd.fresh = true;
        Ok(())
    }

    /// Sample `(times, q)` at the period (see [`trajectory::sample`]) and stream it from the next frame
    /// on, one setpoint per cycle, then hold its last point. The first setpoint must be within one step
    /// of the last target sent (or of the measured joints when none was sent).
    /// Returns the number of setpoints.
    pub fn trajectory(&self, times: &[f64], q: &[[f64; 6]], t_call: f64) -> Result<usize, Error> {
        let setpoints = trajectory::sample(times, q, self.cfg.period, &self.cfg.limits)?;
        let mut s = lock(&self.shared);
        Self::check_commandable(&s, "trajectory")?;
        let reference = match (s.cmd.mode == mode::SERVOJ, s.sent_target, s.last_q) {
            (true, Some(t), _) | (_, Some(t), None) => t,
            (_, _, Some(q)) => q,
            (_, None, None) => {
                return Err(Error::State(
                    "trajectory refused: no state frame received yet".into(),
                ));
            }
        };
        self.cfg.limits.check_step(
            &reference,
            &setpoints[0],
            "trajectory start (from the arm's current setpoint)",
        )?;
        let n = setpoints.len();
        s.cmd.mode = mode::SERVOJ;
        s.cmd.values = setpoints[n - 1];
        s.cmd.target_time = t_call;
        s.cmd.fresh = true;
        s.traj = Some(Trajectory { setpoints, next: 0 });
        Ok(n)
    }

    /// Stream joint speeds `(6,)` rad/s until monotonic `deadline`, then zero speed.
    pub fn speedj(&self, qd: [f64; 6], t_call: f64, deadline: f64) -> Result<(), Error> {
        if qd.iter().any(|v| !v.is_finite()) || !deadline.is_finite() {
            return Err(value(format!(
                "speedj: speeds and deadline must be finite, got {qd:?}"
            )));
        }
        let mut s = lock(&self.shared);
        Self::check_commandable(&s, "speedj")?;
        s.traj = None;
        s.cmd.mode = mode::SPEEDJ;
        s.cmd.values = qd;
        s.cmd.target_time = t_call;
        s.cmd.speed_deadline = deadline;
        s.cmd.fresh = true;
        Ok(())
    }

    /// Idle (the program holds the last setpoint), unless in freedrive; drops a trajectory.
    pub fn hold(&self) {
        let mut s = lock(&self.shared);
        s.traj = None;
        if s.cmd.mode != mode::FREEDRIVE {
            s.cmd.mode = mode::IDLE;
        }
    }

    /// Queue the freedrive START (enter) or STOP action.
    pub fn freedrive(&self, on: bool) {
        let mut s = lock(&self.shared);
        if on {
            s.traj = None;
            s.cmd.mode = mode::FREEDRIVE;
            s.cmd.freedrive_action = freedrive::START;
            s.sent_target = None;
        } else if s.cmd.mode == mode::FREEDRIVE {
            s.cmd.freedrive_action = freedrive::STOP;
        }
    }

    /// Idle once the STOP action went out; true if it did.
    #[must_use]
    pub fn end_freedrive(&self) -> bool {
        let mut s = lock(&self.shared);
        if s.cmd.freedrive_action == freedrive::NOOP {
            s.cmd.mode = mode::IDLE;
            true
        } else {
            false
        }
    }

    /// Send STOPPED from the next frame on.
    pub fn stop_program(&self) {
        let mut s = lock(&self.shared);
        s.traj = None;
        s.cmd.mode = mode::STOPPED;
    }

    pub fn idle(&self) {
        let mut s = lock(&self.shared);
        s.traj = None;
        s.cmd.mode = mode::IDLE;
    }

    /// The control program connected on `conn`: send to it from the next frame on (the stream keeps a
    /// duplicate of the socket).
    pub fn attach_reverse(&self, conn: BorrowedFd<'_>) -> Result<(), Error> {
        let fd = conn
            .try_clone_to_owned()
            .map_err(|e| value(format!("stream: cannot duplicate the reverse socket: {e}")))?;
        let mut s = lock(&self.shared);
        if let Some(e) = &s.link_error {
            return Err(Error::State(format!(
                "stream: the realtime link is lost ({e})"
            )));
        }
        s.reverse = Some(fd);
        Ok(())
    }

    /// Stop sending to the program.
    pub fn detach_reverse(&self) {
        lock(&self.shared).reverse = None;
    }

    // ---- reading -----------------------------------------------------------------------------------------

    #[must_use]
    pub fn mode(&self) -> i32 {
        lock(&self.shared).cmd.mode
    }

    #[must_use]
    pub fn sent_target(&self) -> Option<[f64; 6]> {
        lock(&self.shared).sent_target
    }

    /// `(setpoints sent, setpoints)` of the current trajectory, None without one.
    #[must_use]
    pub fn trajectory_progress(&self) -> Option<(usize, usize)> {
        lock(&self.shared)
            .traj
            .as_ref()
            .map(|t| (t.next, t.setpoints.len()))
    }

    #[must_use]
    pub fn fault(&self) -> Option<String> {
        lock(&self.shared).fault.clone()
    }

    #[must_use]
    pub fn stats(&self) -> Stats {
        lock(&self.shared).stats
    }

    /// The timing log's rows, oldest first (see [`crate::log`]).
    #[must_use]
    pub fn log_rows(&self) -> Vec<[f64; crate::log::COLUMNS]> {
        lock(&self.shared).log.rows()
    }

    /// Clear the log and the counters; with `capacity`, resize the ring.
    pub fn clear_log(&self, capacity: Option<usize>) {
        let mut s = lock(&self.shared);
        s.log = Log::new(capacity.unwrap_or(s.log.capacity()));
        s.stats = Stats::default();
    }

    #[must_use]
    pub fn log_capacity(&self) -> usize {
        lock(&self.shared).log.capacity()
    }

    /// Wait up to `timeout` for a frame newer than `after` frames, or for an event, or for the thread to
    /// end. Returns the newest snapshot (None if no frame came) and every pending event.
    pub fn wait(&self, after: u64, timeout: Duration) -> (Option<Snapshot>, Vec<Event>, bool) {
        let (m, cv) = &*self.shared;
        let g = m.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        let (mut g, _) = cv
            .wait_timeout_while(g, timeout, |s| {
                s.frames == after && s.events.is_empty() && !s.ended
            })
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        let snap = (g.frames != after).then(|| Snapshot {
            frames: g.frames,
            batch: g.batch,
            t_recv: g.t_recv,
            raw: g.raw.clone(),
        });
        let events = g.events.drain(..).collect();
        (snap, events, g.ended)
    }
}

impl Drop for Stream {
    fn drop(&mut self) {
        self.stop();
    }
}

// ---- the thread ------------------------------------------------------------------------------------------

fn setup_thread(cfg: &Config) -> Vec<String> {
    let mut warnings = Vec::new();
    if let Some(ns) = cfg.timer_slack_ns {
        // SAFETY: prctl(PR_SET_TIMERSLACK) takes a plain integer and touches only the calling thread.
        let r = unsafe { libc::prctl(libc::PR_SET_TIMERSLACK, ns as libc::c_ulong, 0, 0, 0) };
        if r != 0 {
            warnings.push(format!("timer slack {ns} ns refused ({})", errno_text()));
        }
    }
    if let Some(p) = cfg.realtime_priority {
        let param = libc::sched_param { sched_priority: p };
        // SAFETY: pid 0 is the calling thread; `param` is a valid sched_param.
        let r = unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &raw const param) };
        if r != 0 {
            warnings.push(format!(
                "SCHED_FIFO {p} refused ({}); running with normal priority",
                errno_text()
            ));
        }
    }
    warnings
}

enum Wake {
    Data(usize),
    Timeout,
    Closed(String),
}

fn readable_now(fd: RawFd) -> bool {
    let mut pfd = libc::pollfd {
        fd,
        events: libc::POLLIN,
        revents: 0,
    };
    // SAFETY: one valid pollfd; a zero timeout never blocks.
    unsafe { libc::poll(&raw mut pfd, 1, 0) != 0 }
}

/// Sleep until `spin_s` before `expected`, then poll without sleeping until the socket is readable (or
/// a period after `expected`, when the frame is late and the blocking poll takes over).
fn spin_until_frame(fd: RawFd, expected: f64, spin_s: f64, period: f64) {
    let now = monotonic();
    let wake = expected - spin_s;
    if wake > now {
        std::thread::sleep(Duration::from_secs_f64(wake - now));
    }
    let give_up = expected + period;
    while !readable_now(fd) && monotonic() < give_up {
        std::hint::spin_loop();
    }
}

fn poll_recv(fd: RawFd, buf: &mut [u8], timeout_ms: i32) -> Wake {
    let mut pfd = libc::pollfd {
        fd,
        events: libc::POLLIN,
        revents: 0,
    };
    // SAFETY: one valid pollfd.
    let r = unsafe { libc::poll(&raw mut pfd, 1, timeout_ms) };
    if r < 0 {
        let e = std::io::Error::last_os_error();
        return if e.kind() == std::io::ErrorKind::Interrupted {
            Wake::Timeout
        } else {
            Wake::Closed(format!("realtime poll failed: {e}"))
        };
    }
    if r == 0 {
        return Wake::Timeout;
    }
    // SAFETY: `buf` is valid for `buf.len()` bytes.
    let n = unsafe { libc::recv(fd, buf.as_mut_ptr().cast(), buf.len(), libc::MSG_DONTWAIT) };
    if n == 0 {
        return Wake::Closed("realtime connection closed by the controller".into());
    }
    if n < 0 {
        let e = std::io::Error::last_os_error();
        return match e.kind() {
            std::io::ErrorKind::WouldBlock | std::io::ErrorKind::Interrupted => Wake::Timeout,
            _ => Wake::Closed(format!("realtime connection failed: {e}")),
        };
    }
    Wake::Data(n as usize)
}

/// The program closed its end (checked without blocking).
fn reverse_closed(fd: RawFd) -> bool {
    let mut b = [0u8; 64];
    // SAFETY: `b` is valid for 64 bytes.
    let n = unsafe { libc::recv(fd, b.as_mut_ptr().cast(), b.len(), libc::MSG_DONTWAIT) };
    if n == 0 {
        return true;
    }
    if n < 0 {
        let e = std::io::Error::last_os_error();
        return !matches!(
            e.kind(),
            std::io::ErrorKind::WouldBlock | std::io::ErrorKind::Interrupted
        );
    }
    false // the program sent something (it does not normally): ignored
}

fn send_all(fd: RawFd, msg: &[u8; message::LEN]) -> Result<(), String> {
    // SAFETY: `msg` is valid for LEN bytes; MSG_NOSIGNAL: a broken pipe is an error, not a signal.
    let n = unsafe {
        libc::send(
            fd,
            msg.as_ptr().cast(),
            msg.len(),
            libc::MSG_DONTWAIT | libc::MSG_NOSIGNAL,
        )
    };
    if n < 0 {
        return Err(format!(
            "reverse interface: connection to the control program broke: {}",
            errno_text()
        ));
    }
    if n as usize != msg.len() {
        return Err("reverse interface: the control program stopped reading its socket".into());
    }
    Ok(())
}

fn run(shared: &SharedLock, stop: &AtomicBool, rt: &OwnedFd, cfg: &Config) {
    let warnings = setup_thread(cfg);
    {
        let mut s = lock(shared);
        s.events.extend(warnings.into_iter().map(Event::Warning));
        shared.1.notify_all();
    }
    let mut splitter = Splitter::new(&cfg.accepted_lengths);
    let mut buf = vec![0u8; 65536];
    let mut expected = 0.0;
    let lost = loop {
        if stop.load(Ordering::SeqCst) {
            break None;
        }
        if cfg.spin_s > 0.0 && expected > 0.0 {
            spin_until_frame(rt.as_raw_fd(), expected, cfg.spin_s, cfg.period);
        }
        let wake = poll_recv(rt.as_raw_fd(), &mut buf, cfg.poll_timeout_ms);
        if stop.load(Ordering::SeqCst) {
            break None;
        }
        let n = match wake {
            Wake::Timeout => continue,
            Wake::Closed(why) => break Some(why),
            Wake::Data(n) => n,
        };
        let t_recv = monotonic();
        let (count, newest) = splitter.feed(&buf[..n]);
        let Some(frame) = newest else { continue };
        expected = t_recv + cfg.period;
        let mut s = lock(shared);
        s.stats.bad_frames = splitter.bad_frames;
        s.stats.skipped_bytes = splitter.skipped_bytes;
        cycle(&mut s, cfg, &frame, count, t_recv);
        s.frames += count as u64;
        s.batch = count;
        s.t_recv = t_recv;
        s.raw.clear();
        s.raw.extend_from_slice(splitter.last_raw());
        s.last_q = Some(frame.q_actual);
        drop(s);
        shared.1.notify_all();
    };
    let mut s = lock(shared);
    if let Some(why) = lost {
        s.reverse = None; // send nothing further
        s.link_error = Some(why.clone());
        s.events.push_back(Event::LinkLost(why));
    }
    s.ended = true;
    drop(s);
    shared.1.notify_all();
}

fn hold_on_fault(s: &mut Shared, why: String) {
    s.traj = None;
    s.cmd.mode = mode::IDLE;
    s.cmd.fresh = false;
    s.stats.faults += 1;
    s.fault = Some(why.clone());
    s.events.push_back(Event::Fault(why));
}

fn track_lateness(s: &mut Shared, cfg: &Config, late: bool) -> bool {
    if cfg.storm_late == 0 {
        return false;
    }
    s.late_ring.push_back(late);
    s.late_in_window += u32::from(late);
    if s.late_ring.len() > cfg.storm_window as usize {
        if let Some(true) = s.late_ring.pop_front() {
            s.late_in_window -= 1;
        }
    }
    s.late_in_window >= cfg.storm_late
}

/// One cycle: pick this frame's setpoint, check it, send it, log it (holding the lock).
fn cycle(s: &mut Shared, cfg: &Config, frame: &Frame, count: usize, t_recv: f64) {
    let late = count > 1;
    s.stats.cycles += 1;
    s.stats.missed_periods += (count - 1) as u64;
    s.stats.late_cycles += u64::from(late);
    let storm = track_lateness(s, cfg, late);
    let mut t_send = f64::NAN;
    let mut latency = f64::NAN;
    if let Some(fd) = s.reverse.as_ref().map(AsRawFd::as_raw_fd) {
        if reverse_closed(fd) {
            s.reverse = None;
            s.events.push_back(Event::ProgramEnded(
                "the control program closed the reverse interface".into(),
            ));
        } else {
            if storm && s.fault.is_none() {
                let why = format!(
                    "missed-deadline storm: {} late cycles in the last {}",
                    s.late_in_window,
                    s.late_ring.len()
                );
                hold_on_fault(s, why);
            }
            let (send_mode, values, scaled) = setpoint(s, cfg, frame);
            let fresh = std::mem::replace(&mut s.cmd.fresh, false);
            match message::pack(cfg.read_timeout_ms, &values, send_mode, scaled) {
                Err(e) => hold_on_fault(s, format!("setpoint not sent: {e}")),
                Ok(msg) => match send_all(fd, &msg) {
                    Err(why) => {
                        s.reverse = None;
                        s.events.push_back(Event::ProgramEnded(why));
                    }
                    Ok(()) => {
                        t_send = monotonic();
                        s.stats.sent += 1;
                        if fresh {
                            latency = t_send - s.cmd.target_time;
                        }
                        if send_mode == mode::STOPPED {
                            s.reverse = None;
                            s.events.push_back(Event::StoppedByHost);
                        }
                    }
                },
            }
        }
        if t_send.is_nan() {
            s.stats.missed_periods += 1;
        }
    }
    s.log
        .record([t_recv, t_send, frame.test_value, count as f64, latency]);
}

/// This cycle's `(mode, values, scaled)`; an invalid servoj setpoint turns into a hold (IDLE at the last
/// valid position) and a fault.
fn setpoint(s: &mut Shared, cfg: &Config, frame: &Frame) -> (i32, [f64; 6], bool) {
    match s.cmd.mode {
        mode::FREEDRIVE => {
            let a = std::mem::replace(&mut s.cmd.freedrive_action, freedrive::NOOP);
            s.sent_target = None;
            (
                mode::FREEDRIVE,
                [f64::from(a), 0.0, 0.0, 0.0, 0.0, 0.0],
                false,
            )
        }
        mode::SERVOJ => {
            let q = match s.traj.as_mut() {
                Some(t) => {
                    let q = t.setpoints[t.next.min(t.setpoints.len() - 1)];
                    t.next = (t.next + 1).min(t.setpoints.len());
                    q
                }
                None => s.cmd.values,
            };
            let reference = s.sent_target.unwrap_or(frame.q_actual);
            let check = cfg
                .limits
                .check_point(&q, "servoj setpoint")
                .and_then(|()| cfg.limits.check_step(&reference, &q, "servoj setpoint"));
            match check {
                Ok(()) => {
                    s.sent_target = Some(q);
                    (mode::SERVOJ, q, true)
                }
                Err(e) => {
                    hold_on_fault(s, format!("{e}; not sent, holding"));
                    (mode::IDLE, reference, true)
                }
            }
        }
        mode::SPEEDJ => {
            s.sent_target = None; // the controller leaves servo mode: the next servoj starts from q
            let v = if monotonic() > s.cmd.speed_deadline {
                [0.0; 6]
            } else {
                s.cmd.values
            };
            (mode::SPEEDJ, v, true)
        }
        m => (m, s.cmd.values, true),
    }
}
