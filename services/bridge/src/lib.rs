//! Cross-host bridge over zenoh: poses out/in, raw samples in from remote drivers, clock offsets between hosts
