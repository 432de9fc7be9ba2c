//! Record the bus into MCAP and replay it: raw samples, poses, status, lab and registration files
