//! One integration-test binary for the whole system: real `asor` processes,
//! real files, deadlines instead of sleeps.

mod armgate;
mod cli;
mod crash;
mod expert;
mod launch;
mod learn;
mod pipeline;
mod premise;
mod replace;
mod replay;
mod rrd;
mod secure;
mod tidy;
mod twohost;
