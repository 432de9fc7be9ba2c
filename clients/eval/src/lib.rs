//! Evaluation of trackers (seeds 001 and 002): trueness, precision, RMSE, jitter, tracking volume, rate and latency, with tables and plots
