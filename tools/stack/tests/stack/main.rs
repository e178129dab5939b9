//! The reference stacks' integration tests, one binary (four links instead of one).

mod clearance;
mod externals;
mod recovery;
mod reference;
mod split;
