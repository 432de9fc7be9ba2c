//! Registration solvers: pure functions over nalgebra types.
