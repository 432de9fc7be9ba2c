//! Lighthouse sweep driver: sweep timings from a serial timing board or a simulated base station, angles (seed 002 eq. 5-6) and the rigid-body pose by Newton's method (eq. 7-19)
