//! Built-in environments with their teachers.

pub mod bubblesort;
