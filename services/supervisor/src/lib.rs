//! The fleet's supervisor (`fastreg fleet up`): the fleet description (`deploy/fleet.toml`), one
//! child per process with restarts by policy, and a simulated fleet run watched from outside (the
//! demo, `fleet bench`, `fleet soak`) with its scoring against ground truth.

pub mod scenario;
pub mod score;
pub mod supervisor;
pub mod usage;

pub use scenario::{Outcome, PROCESSES, Scenario, cast_drive};
pub use supervisor::{FleetFile, ProcessSpec, Restart, Supervisor, up};
