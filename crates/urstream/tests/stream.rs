//! The stream against a scripted controller on loopback: frames in on a TCP socket, messages out on a
//! second one, a kinematic arm that moves to each servoj setpoint it receives.

use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::os::fd::AsFd;
use std::time::Duration;

use urstream::frame::synthetic;
use urstream::message::mode;
use urstream::stream::{Config, Event, Stream};
use urstream::trajectory::Limits;

const PERIOD: f64 = 0.002;

fn pair() -> (TcpStream, TcpStream) {
    let l = TcpListener::bind("127.0.0.1:0").unwrap();
    let a = TcpStream::connect(l.local_addr().unwrap()).unwrap();
    let (b, _) = l.accept().unwrap();
    a.set_nodelay(true).unwrap();
    b.set_nodelay(true).unwrap();
    (a, b)
}

fn config(step: f64, storm_late: u32) -> Config {
    Config {
        period: PERIOD,
        read_timeout_ms: 50,
        poll_timeout_ms: 100,
        realtime_priority: None,
        timer_slack_ns: Some(1),
        spin_s: 0.0,
        limits: Limits::new([-6.0; 6], [6.0; 6], [step; 6]).unwrap(),
        storm_late,
        storm_window: 20,
        log_capacity: 10_000,
        accepted_lengths: vec![1140],
    }
}

struct Rig {
    stream: Stream,
    ctrl_rt: TcpStream,
    ctrl_rev: TcpStream,
    q: [f64; 6],
    t: f64,
}

fn rig(q0: [f64; 6], cfg: Config) -> Rig {
    let (host_rt, ctrl_rt) = pair();
    let (host_rev, ctrl_rev) = pair();
    ctrl_rev
        .set_read_timeout(Some(Duration::from_secs(2)))
        .unwrap();
    let stream = Stream::start(host_rt.as_fd(), cfg).unwrap();
    stream.reset(q0);
    stream.attach_reverse(host_rev.as_fd()).unwrap();
    Rig {
        stream,
        ctrl_rt,
        ctrl_rev,
        q: q0,
        t: 0.0,
    }
}

fn read_msg(s: &mut TcpStream) -> (i32, [f64; 6]) {
    let mut b = [0u8; 32];
    s.read_exact(&mut b).unwrap();
    let w = |i: usize| i32::from_be_bytes(b[4 * i..4 * i + 4].try_into().unwrap());
    (w(7), std::array::from_fn(|j| f64::from(w(j + 1)) / 1e6))
}

impl Rig {
    /// Send `batch` frames at once, read the one reply, move the arm to a servoj setpoint.
    fn cycle(&mut self, batch: usize) -> (i32, [f64; 6]) {
        let mut buf = Vec::new();
        for _ in 0..batch {
            self.t += PERIOD;
            buf.extend(synthetic(1140, self.t, &self.q, 0.0));
        }
        self.ctrl_rt.write_all(&buf).unwrap();
        let (m, v) = read_msg(&mut self.ctrl_rev);
        if m == mode::SERVOJ {
            self.q = v;
        }
        (m, v)
    }

    /// Events until `done` says so or 2 s pass; and whether the thread ended.
    fn events_until(&self, done: impl Fn(&[Event]) -> bool) -> (Vec<Event>, bool) {
        let deadline = std::time::Instant::now() + Duration::from_secs(2);
        let mut all = Vec::new();
        let mut frames = 0;
        loop {
            let (snap, ev, ended) = self.stream.wait(frames, Duration::from_millis(50));
            if let Some(s) = snap {
                frames = s.frames;
            }
            all.extend(ev);
            if done(&all) || ended || std::time::Instant::now() > deadline {
                return (all, ended);
            }
        }
    }
}

#[test]
fn a_straight_line_reaches_its_target_one_setpoint_per_frame() {
    let q0 = [0.1, -1.0, 1.0, -1.5, -1.5, 0.0];
    let q1 = [0.3, -0.9, 0.8, -1.5, -1.3, 0.2];
    let mut r = rig(q0, config(0.01, 0));
    let (m, _) = r.cycle(1);
    assert_eq!(m, mode::IDLE);
    let n = r.stream.trajectory(&[0.0, 0.5], &[q0, q1], 0.0).unwrap();
    assert_eq!(n, 250);
    let mut prev = q0;
    for _ in 0..n {
        let (m, v) = r.cycle(1);
        assert_eq!(m, mode::SERVOJ);
        for j in 0..6 {
            assert!((v[j] - prev[j]).abs() <= 0.2 * PERIOD / 0.5 * 1.01 + 2e-6);
        }
        prev = v;
    }
    for j in 0..6 {
        assert!(
            (r.q[j] - q1[j]).abs() < 1e-6,
            "joint {j}: {} vs {}",
            r.q[j],
            q1[j]
        );
    }
    assert_eq!(r.stream.trajectory_progress(), Some((n, n)));
    let (m, v) = r.cycle(1); // holds the last point
    assert_eq!(m, mode::SERVOJ);
    assert!((v[0] - q1[0]).abs() < 1e-6);
    let stats = r.stream.stats();
    assert_eq!(stats.sent, n as u64 + 2);
    assert_eq!(stats.missed_periods, 0);
    let rows = r.stream.log_rows();
    assert_eq!(rows.len(), n + 2);
    assert!(rows.iter().all(|row| row[1] >= row[0]));
}

#[test]
fn spinning_before_the_frame_streams_the_same_setpoints() {
    let q0 = [0.0; 6];
    let q1 = [0.05; 6];
    let mut cfg = config(0.01, 0);
    cfg.spin_s = 0.0003;
    let mut r = rig(q0, cfg);
    r.cycle(1);
    let n = r.stream.trajectory(&[0.0, 0.1], &[q0, q1], 0.0).unwrap();
    for _ in 0..n {
        std::thread::sleep(Duration::from_micros(1500));
        assert_eq!(r.cycle(1).0, mode::SERVOJ);
    }
    assert!((r.q[0] - q1[0]).abs() < 1e-6);
    assert_eq!(r.stream.stats().missed_periods, 0);
}

#[test]
fn invalid_input_is_refused_and_nothing_changes() {
    let q0 = [0.0; 6];
    let r = rig(q0, config(0.01, 0));
    let mut r = r;
    r.cycle(1);
    let mut nan = [0.1; 6];
    nan[2] = f64::NAN;
    assert!(r
        .stream
        .servoj(nan, 0.0)
        .unwrap_err()
        .to_string()
        .contains("joint 2 is not finite"));
    assert!(r
        .stream
        .servoj([7.0; 6], 0.0)
        .unwrap_err()
        .to_string()
        .contains("outside its limits"));
    let far = [0.5; 6];
    let e = r
        .stream
        .trajectory(&[0.0, 10.0], &[far, far], 0.0)
        .unwrap_err();
    assert!(e.to_string().contains("trajectory start"), "{e}");
    let (m, _) = r.cycle(1);
    assert_eq!(m, mode::IDLE, "a refused command left the slot as it was");
    assert!(r.stream.fault().is_none());
}

#[test]
fn a_servoj_jump_is_never_sent_the_stream_holds_and_reports() {
    let mut r = rig([0.0; 6], config(0.01, 0));
    r.cycle(1);
    r.stream.servoj([0.005; 6], 0.0).unwrap();
    assert_eq!(r.cycle(1).0, mode::SERVOJ);
    r.stream.servoj([0.5; 6], 0.0).unwrap(); // within limits, but 0.495 rad in one period
    let (m, v) = r.cycle(1);
    assert_eq!(m, mode::IDLE);
    assert!(
        (v[0] - 0.005).abs() < 1e-6,
        "held at the last setpoint sent"
    );
    let fault = |ev: &[Event]| {
        ev.iter()
            .any(|e| matches!(e, Event::Fault(f) if f.contains("over its limit")))
    };
    assert!(fault(&r.events_until(fault).0));
    assert!(
        r.stream.servoj([0.005; 6], 0.0).is_err(),
        "commands refused while the fault holds"
    );
    r.stream.reset(r.q);
    r.stream.servoj([0.006; 6], 0.0).unwrap();
    assert_eq!(r.cycle(1).0, mode::SERVOJ);
}

#[test]
fn a_missed_deadline_storm_holds() {
    let q0 = [0.0; 6];
    let q1 = [0.2; 6];
    let mut r = rig(q0, config(0.01, 5));
    r.cycle(1);
    r.stream.trajectory(&[0.0, 1.0], &[q0, q1], 0.0).unwrap();
    for _ in 0..4 {
        assert_eq!(r.cycle(2).0, mode::SERVOJ);
    }
    assert_eq!(
        r.cycle(2).0,
        mode::IDLE,
        "the fifth late cycle in the window holds"
    );
    let storm = |ev: &[Event]| {
        ev.iter()
            .any(|e| matches!(e, Event::Fault(f) if f.contains("storm")))
    };
    assert!(storm(&r.events_until(storm).0));
    assert_eq!(r.stream.trajectory_progress(), None);
    assert_eq!(r.stream.stats().late_cycles, 5);
}

#[test]
fn a_dropped_realtime_connection_ends_the_stream_and_nothing_more_is_sent() {
    let mut r = rig([0.0; 6], config(0.01, 0));
    r.cycle(1);
    r.stream.servoj([0.001; 6], 0.0).unwrap();
    r.cycle(1);
    r.ctrl_rt.shutdown(std::net::Shutdown::Both).unwrap();
    let (ev, ended) = r.events_until(|_| false);
    assert!(ended);
    assert!(ev
        .iter()
        .any(|e| matches!(e, Event::LinkLost(w) if w.contains("closed by the controller"))));
    assert!(r.stream.join(Duration::from_secs(1)));
    r.ctrl_rev
        .set_read_timeout(Some(Duration::from_millis(100)))
        .unwrap();
    let mut b = [0u8; 32];
    assert!(
        r.ctrl_rev.read(&mut b).map_or(true, |n| n == 0),
        "a message after the link was lost"
    );
}

#[test]
fn the_program_closing_its_end_is_reported() {
    let mut r = rig([0.0; 6], config(0.01, 0));
    r.cycle(1);
    r.ctrl_rev.shutdown(std::net::Shutdown::Both).unwrap();
    r.t += PERIOD;
    r.ctrl_rt
        .write_all(&synthetic(1140, r.t, &r.q, 0.0))
        .unwrap();
    let is_end = |ev: &[Event]| ev.iter().any(|e| matches!(e, Event::ProgramEnded(_)));
    let (ev, _) = r.events_until(is_end);
    assert!(is_end(&ev), "{ev:?}");
    r.stream.servoj([0.001; 6], 0.0).unwrap();
    r.t += PERIOD;
    r.ctrl_rt
        .write_all(&synthetic(1140, r.t, &r.q, 0.0))
        .unwrap();
    let _ = r.events_until(|_| false);
    assert_eq!(
        r.stream.stats().sent,
        1,
        "nothing sent after the program ended"
    );
}
