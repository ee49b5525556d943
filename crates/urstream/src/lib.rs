//! A UR servo stream that runs on its own OS thread and never touches Python.
//!
//! Each realtime frame (port 30003) wakes the thread. It parses the frame ([`frame`]), takes this cycle's
//! setpoint from the command slot or from a trajectory sampled at the control period ([`trajectory`]),
//! checks it against the joint limits and the step limit, packs it ([`message`]) and sends it over the
//! reverse interface. Then it publishes the frame to the waiting readers and logs the cycle ([`log`]).
//! [`stream::Stream`] is the handle that the binding layer wraps.
//!
//! [`ik`] is the arm's inverse kinematics for a whole sampled path (the safety check's IK of a motion
//! before it is accepted); it is pure computation and shares nothing with the stream.
//!
//! Safety rules:
//! - a setpoint that is not finite, outside the joint limits, or more than one step from the last one sent is
//!   never sent: the stream holds and reports a fault;
//! - when the realtime connection is lost, nothing more is sent;
//! - a storm of missed deadlines (too many late cycles within a window) holds the arm and reports a fault.

pub mod clock;
pub mod error;
pub mod frame;
pub mod ik;
pub mod log;
pub mod message;
pub mod stream;
pub mod trajectory;

pub use error::Error;
