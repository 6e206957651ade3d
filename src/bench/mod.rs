//! Benchmark harnesses, apart from the product code: `hilt bench train|serve|workers` parse
//! their flags here and run them. Each measures the service the way it is used (the training
//! loop, a server on loopback driven through the typed client [`crate::wire::Client`], real
//! `hilt worker` processes), and prints the figures the README quotes.

pub mod serve;
pub mod train;
pub mod workers;
